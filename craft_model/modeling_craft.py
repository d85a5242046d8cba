"""CRAFT: causal transformer encoder-decoder over action-free contexts (paper Section 3.4).

state tokens  s_0 .. s_T   -> embed -> causal self-attention (RoPE) -> u^s_0 .. u^s_T
reward tokens (rho_t, reset_t) -> embed -> causal self-attention (RoPE) -> u^r_0 .. u^r_T
h_i = cross-attention(query u^s_{i+1}; keys u^s_0..u^s_i; values u^r_0..u^r_i)  (RoPE: query
      position i+1, key positions j), then psi(h_i) -> mu, log-variance.

Output t (the belief for acting at s_t) is h_{t-1}; output 0 is the prior. Incremental
inference keeps keys and values of the three attentions in a per-row cache, see `CraftCache`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from craft_model.configuration_craft import CraftConfig
from craft_model.modeling_belief import BeliefCache, BeliefModel

CACHE_CHUNK = 256  # first cache capacity; it doubles when full


class RotaryEmbedding(nn.Module):
    """RoPE (Su et al.): rotate pairs of query/key dimensions by angles position * theta_i,
    theta_i = base^(-2i/d), so that q_m . k_n depends on m - n only.

    Dimension i is paired with i + d/2 (a fixed permutation of the paper's adjacent pairs).
    Angles are tabulated once in float64 so that long positions keep their precision, and so
    that the full pass and the incremental step read the very same numbers.
    """

    def __init__(self, head_dim: int, max_positions: int, base: float):
        super().__init__()
        inv_freq = base ** (-torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim)
        angles = torch.arange(max_positions, dtype=torch.float64)[:, None] * inv_freq  # (P, d/2)
        self.register_buffer("cos", angles.cos().float(), persistent=False)
        self.register_buffer("sin", angles.sin().float(), persistent=False)

    def forward(self, x: Tensor, positions: Tensor) -> Tensor:
        """x (B, H, T, d); positions long, (1, T) or (B, T)."""
        cos = self.cos[positions].unsqueeze(1).to(x.dtype)  # (B|1, 1, T, d/2)
        sin = self.sin[positions].unsqueeze(1).to(x.dtype)
        x1, x2 = x.chunk(2, dim=-1)
        return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


def write_slot(cache: Tensor, positions: Tensor, value: Tensor) -> None:
    """cache (B, H, C, d) <- value (B, H, 1, d) at each row's own slot positions (B, 1)."""
    rows = torch.arange(cache.shape[0], device=cache.device)
    cache[rows, :, positions[:, 0]] = value[:, :, 0].to(cache.dtype)


class RotaryAttention(nn.Module):
    """Multi-head attention whose queries, keys and values may come from different streams."""

    def __init__(self, config: CraftConfig):
        super().__init__()
        d = config.d_model
        self.n_heads = config.n_heads
        self.query = nn.Linear(d, d, bias=False)
        self.key = nn.Linear(d, d, bias=False)
        self.value = nn.Linear(d, d, bias=False)
        self.proj = nn.Linear(d, d)
        self.dropout = config.dropout
        self.resid_dropout = nn.Dropout(config.dropout)

    def _heads(self, x: Tensor) -> Tensor:
        B, T, C = x.shape
        return x.view(B, T, self.n_heads, C // self.n_heads).transpose(1, 2)  # (B, H, T, hd)

    def q(self, x: Tensor, rope: RotaryEmbedding, positions: Tensor) -> Tensor:
        return rope(self._heads(self.query(x)), positions)

    def k(self, x: Tensor, rope: RotaryEmbedding, positions: Tensor) -> Tensor:
        return rope(self._heads(self.key(x)), positions)

    def v(self, x: Tensor) -> Tensor:
        return self._heads(self.value(x))

    def attend(self, q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None,
               is_causal: bool = False) -> Tensor:
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal,
                                           dropout_p=self.dropout if self.training else 0.0)
        B, H, T, hd = y.shape
        y = y.to(self.proj.weight.dtype)  # a step's bf16 cache gives bf16 heads
        return self.resid_dropout(self.proj(y.transpose(1, 2).reshape(B, T, H * hd)))


class FeedForward(nn.Module):
    def __init__(self, config: CraftConfig):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(config.d_model, config.ffn_dim), nn.GELU(),
            nn.Linear(config.ffn_dim, config.d_model), nn.Dropout(config.dropout),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class AttentionBlock(nn.Module):
    """Pre-norm attention and feed-forward, the layers both block kinds share."""

    def __init__(self, config: CraftConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.d_model)
        self.attn = RotaryAttention(config)
        self.ln_2 = nn.LayerNorm(config.d_model)
        self.ffn = FeedForward(config)


class SelfAttentionBlock(AttentionBlock):
    """Pre-norm causal self-attention block with RoPE (state encoder and reward stream)."""

    def forward(self, x: Tensor, rope: RotaryEmbedding) -> Tensor:
        """Full pass over positions 0..T-1 of x (B, T, d)."""
        pos = torch.arange(x.shape[1], device=x.device)[None]  # (1, T)
        h = self.ln_1(x)
        a = self.attn
        x = x + a.attend(a.q(h, rope, pos), a.k(h, rope, pos), a.v(h), is_causal=True)
        return x + self.ffn(self.ln_2(x))

    def step(self, x: Tensor, rope: RotaryEmbedding, k_cache: Tensor, v_cache: Tensor,
             pos: Tensor, n_max: int) -> Tensor:
        """One token per row, x (B, 1, d) at positions pos (B, 1); caches its key and value."""
        h = self.ln_1(x)
        a = self.attn
        write_slot(k_cache, pos, a.k(h, rope, pos))
        write_slot(v_cache, pos, a.v(h))
        slots = torch.arange(n_max + 1, device=x.device)
        mask = (slots[None] <= pos)[:, None, None]  # (B, 1, 1, L): own row's tokens only
        q = a.q(h, rope, pos).to(k_cache.dtype)
        x = x + a.attend(q, k_cache[:, :, :n_max + 1], v_cache[:, :, :n_max + 1], mask=mask)
        return x + self.ffn(self.ln_2(x))


class CrossAttentionBlock(AttentionBlock):
    """The one-step-shifted cross-attention: query at position i+1 (the state stream), keys
    u^s_j and values u^r_j at positions j <= i. Pre-norm on the query stream; keys and values
    come already normalised from their stacks."""

    def forward(self, x: Tensor, keys: Tensor, values: Tensor, rope: RotaryEmbedding) -> Tensor:
        """x (B, T-1, d): queries at positions 1..T-1; keys, values (B, T-1, d) at 0..T-2."""
        pos = torch.arange(x.shape[1], device=x.device)[None]  # (1, T-1)
        a = self.attn
        q = a.q(self.ln_1(x), rope, pos + 1)
        # a square causal mask over (query i+1, key j) lets query i+1 see keys j <= i
        x = x + a.attend(q, a.k(keys, rope, pos), a.v(values), is_causal=True)
        return x + self.ffn(self.ln_2(x))

    def step(self, x: Tensor, rope: RotaryEmbedding, k_cache: Tensor, v_cache: Tensor,
             pos: Tensor, n_max: int) -> Tensor:
        """Query x (B, 1, d) at positions pos (B, 1) over each row's slots < pos."""
        if n_max == 0:
            return x  # every row is at its context's first token: the caller uses the prior
        slots = torch.arange(n_max, device=x.device)
        mask = slots[None] < pos  # (B, L)
        # rows at position 0 have nothing to attend to; let them see slot 0 to stay finite,
        # the caller replaces their output by the prior
        mask[:, 0] |= pos[:, 0] == 0
        a = self.attn
        q = a.q(self.ln_1(x), rope, pos).to(k_cache.dtype)
        x = x + a.attend(q, k_cache[:, :, :n_max], v_cache[:, :, :n_max],
                         mask=mask[:, None, None])
        return x + self.ffn(self.ln_2(x))

    def cache_key(self, u_s: Tensor, rope: RotaryEmbedding, k_cache: Tensor,
                  pos: Tensor) -> None:
        write_slot(k_cache, pos, self.attn.k(u_s, rope, pos))

    def cache_value(self, u_r: Tensor, v_cache: Tensor, pos: Tensor) -> None:
        write_slot(v_cache, pos, self.attn.v(u_r))


@dataclass
class CraftCache(BeliefCache):
    """Keys and values of every attention layer, (B, n_heads, capacity, head_dim) each, by name
    ("state0.k", "reward0.v", "cross0.k", ...). Row b holds its context at slots
    0..lengths[b]-1; slots beyond are stale and masked. Capacity starts at 256 and doubles, up
    to max_context_len."""

    buffers: dict[str, Tensor]

    @property
    def capacity(self) -> int:
        return next(iter(self.buffers.values())).shape[2]


class CraftBelief(BeliefModel):
    """CRAFT belief model ("craft"; "craft-sd" with `decode_state=True`)."""

    config_class = CraftConfig

    def __init__(self, config: CraftConfig):
        super().__init__(config)
        d = config.d_model
        self.state_embed = nn.Sequential(
            nn.Linear(config.state_dim, config.state_embed_dim), nn.ReLU(),
            nn.Linear(config.state_embed_dim, d),
        )
        # reward token: (normalised arrival reward, reset flag)
        self.reward_embed = nn.Sequential(
            nn.Linear(2, config.reward_embed_dim), nn.ReLU(),
            nn.Linear(config.reward_embed_dim, d),
        )
        self.drop = nn.Dropout(config.dropout)
        self.rope = RotaryEmbedding(d // config.n_heads, config.max_context_len,
                                    config.rope_base)
        self.state_blocks = nn.ModuleList(SelfAttentionBlock(config)
                                          for _ in range(config.n_blocks))
        self.reward_blocks = nn.ModuleList(SelfAttentionBlock(config)
                                           for _ in range(config.n_blocks))
        self.cross_blocks = nn.ModuleList(CrossAttentionBlock(config)
                                          for _ in range(config.n_blocks))
        self.ln_state = nn.LayerNorm(d)
        self.ln_reward = nn.LayerNorm(d)
        self.ln_belief = nn.LayerNorm(d)
        self.head = nn.Linear(d, 2 * config.latent_dim)  # psi: mu and log-variance

    @property
    def model_type(self) -> str:
        return "craft-sd" if self.config.decode_state else "craft"

    def _encode(self, states: Tensor, reward_tokens: Tensor,
                prev_actions: Tensor | None) -> Tensor:
        x = self.drop(self.state_embed(states))  # (B, T, d)
        for block in self.state_blocks:
            x = block(x, self.rope)
        u_s = self.ln_state(x)
        r = self.drop(self.reward_embed(reward_tokens))  # (B, T, d)
        for block in self.reward_blocks:
            r = block(r, self.rope)
        u_r = self.ln_reward(r)
        h = u_s[:, 1:]  # (B, T-1, d): h_i starts from its query u^s_{i+1}
        for block in self.cross_blocks:
            h = block(h, u_s[:, :-1], u_r[:, :-1], self.rope)
        return self.head(self.ln_belief(h))  # (B, T-1, 2L)

    def _new_cache(self, batch_size: int, kv_dtype: torch.dtype | None) -> CraftCache:
        cfg = self.config
        shape = (batch_size, cfg.n_heads, min(CACHE_CHUNK, cfg.max_context_len),
                 cfg.d_model // cfg.n_heads)
        weight = self.head.weight
        names = [f"{stack}{i}.{kv}" for stack in ("state", "reward", "cross")
                 for i in range(cfg.n_blocks) for kv in ("k", "v")]
        return CraftCache(
            lengths=torch.zeros(batch_size, dtype=torch.long, device=weight.device),
            buffers={n: weight.new_zeros(shape, dtype=kv_dtype) for n in names},
        )

    def _grow(self, cache: CraftCache, needed: int) -> None:
        old = cache.capacity
        if needed <= old:
            return
        new = min(max(needed, 2 * old), self.config.max_context_len)
        for name, buf in cache.buffers.items():
            grown = buf.new_zeros(buf.shape[0], buf.shape[1], new, buf.shape[3])
            grown[:, :, :old] = buf
            cache.buffers[name] = grown

    def _step(self, cache: CraftCache, state: Tensor, reward_token: Tensor,
              prev_action: Tensor | None, n_max: int) -> Tensor:
        self._grow(cache, n_max + 1)
        buf = cache.buffers
        pos = cache.lengths[:, None]  # (B, 1): this token's position in each row's context
        x = self.drop(self.state_embed(state))[:, None]  # (B, 1, d)
        for i, block in enumerate(self.state_blocks):
            x = block.step(x, self.rope, buf[f"state{i}.k"], buf[f"state{i}.v"], pos, n_max)
        u_s = self.ln_state(x)
        # the query s_t meets keys s_0..s_{t-1} and values u^r_0..u^r_{t-1}: h_{t-1}
        h = u_s
        for i, block in enumerate(self.cross_blocks):
            h = block.step(h, self.rope, buf[f"cross{i}.k"], buf[f"cross{i}.v"], pos, n_max)
        stats = self.head(self.ln_belief(h))[:, 0]  # (B, 2L)
        # only after the query may s_t become a key and rho_t a value (they serve h_t onwards)
        r = self.drop(self.reward_embed(reward_token))[:, None]  # (B, 1, d)
        for i, block in enumerate(self.reward_blocks):
            r = block.step(r, self.rope, buf[f"reward{i}.k"], buf[f"reward{i}.v"], pos, n_max)
        u_r = self.ln_reward(r)
        for i, block in enumerate(self.cross_blocks):
            block.cache_key(u_s, self.rope, buf[f"cross{i}.k"], pos)
            block.cache_value(u_r, buf[f"cross{i}.v"], pos)
        return stats
