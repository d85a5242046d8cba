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

    def angles(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        """cos, sin (B|1, 1, T, d/2) at positions, long (1, T) or (B, T)."""
        return self.cos[positions].unsqueeze(1), self.sin[positions].unsqueeze(1)

    @staticmethod
    def rotate(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        """x (B, H, T, d) rotated by the angles of `angles`."""
        x1, x2 = x.chunk(2, dim=-1)
        cos, sin = cos.to(x.dtype), sin.to(x.dtype)
        return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)

    def forward(self, x: Tensor, positions: Tensor) -> Tensor:
        """x (B, H, T, d); positions long, (1, T) or (B, T)."""
        return self.rotate(x, *self.angles(positions))


@dataclass
class StepSlots:
    """Where one incremental step's token goes in every row's cache and what it may attend
    to: built once per step (`CraftBelief._slots`) and shared by every layer.

    When all rows are at the same position (a rollout's environments step together), the
    token is written with a slice and attends without masks; rows at different positions
    (after a per-row `clear`) are indexed row by row and masked.
    """

    positions: Tensor  # (B, 1) long: this token's position in each row
    n_max: int  # the largest position
    aligned: bool  # every row is at n_max
    cos: Tensor  # (B|1, 1, 1, d/2): RoPE angles at the token's positions
    sin: Tensor
    self_mask: Tensor | None  # (B, 1, 1, n_max + 1): own row's slots 0..position
    cross_mask: Tensor | None  # (B, 1, 1, n_max): own row's slots < position

    def write(self, cache: Tensor, value: Tensor) -> None:
        """cache (B, H, C, d) <- value (B, H, 1, d) at each row's position."""
        value = value[:, :, 0].to(cache.dtype)
        if self.aligned:
            cache[:, :, self.n_max] = value
        else:
            rows = torch.arange(cache.shape[0], device=cache.device)
            cache[rows, :, self.positions[:, 0]] = value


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

    def q_at(self, x: Tensor, slots: StepSlots) -> Tensor:
        return RotaryEmbedding.rotate(self._heads(self.query(x)), slots.cos, slots.sin)

    def k_at(self, x: Tensor, slots: StepSlots) -> Tensor:
        return RotaryEmbedding.rotate(self._heads(self.key(x)), slots.cos, slots.sin)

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

    def step(self, x: Tensor, k_cache: Tensor, v_cache: Tensor, slots: StepSlots) -> Tensor:
        """One token per row, x (B, 1, d) at `slots`; caches its key and value."""
        h = self.ln_1(x)
        a = self.attn
        slots.write(k_cache, a.k_at(h, slots))
        slots.write(v_cache, a.v(h))
        q = a.q_at(h, slots).to(k_cache.dtype)
        end = slots.n_max + 1
        x = x + a.attend(q, k_cache[:, :, :end], v_cache[:, :, :end], mask=slots.self_mask)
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

    def step(self, x: Tensor, k_cache: Tensor, v_cache: Tensor, slots: StepSlots) -> Tensor:
        """Query x (B, 1, d) at `slots` over each row's slots before its position."""
        if slots.n_max == 0:
            return x  # every row is at its context's first token: the caller uses the prior
        a = self.attn
        q = a.q_at(self.ln_1(x), slots).to(k_cache.dtype)
        end = slots.n_max
        x = x + a.attend(q, k_cache[:, :, :end], v_cache[:, :, :end], mask=slots.cross_mask)
        return x + self.ffn(self.ln_2(x))

    def cache_key(self, u_s: Tensor, k_cache: Tensor, slots: StepSlots) -> None:
        slots.write(k_cache, self.attn.k_at(u_s, slots))

    def cache_value(self, u_r: Tensor, v_cache: Tensor, slots: StepSlots) -> None:
        slots.write(v_cache, self.attn.v(u_r))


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

    def _slots(self, cache: CraftCache, n_max: int, aligned: bool) -> StepSlots:
        pos = cache.lengths[:, None]  # (B, 1): this token's position in each row's context
        if aligned:
            angle = slice(n_max, n_max + 1)
            return StepSlots(pos, n_max, True, self.rope.cos[None, None, angle],
                             self.rope.sin[None, None, angle], None, None)
        cos, sin = self.rope.angles(pos)
        slots = torch.arange(n_max + 1, device=pos.device)[None]  # (1, n_max + 1)
        cross = slots[:, :n_max] < pos  # (B, n_max)
        # rows at position 0 have nothing to attend to; let them see slot 0 to stay finite,
        # the caller replaces their output by the prior
        cross[:, 0] |= pos[:, 0] == 0
        return StepSlots(pos, n_max, False, cos, sin, (slots <= pos)[:, None, None],
                         cross[:, None, None])

    def _step(self, cache: CraftCache, state: Tensor, reward_token: Tensor,
              prev_action: Tensor | None, n_max: int, aligned: bool) -> Tensor:
        self._grow(cache, n_max + 1)
        buf = cache.buffers
        slots = self._slots(cache, n_max, aligned)
        x = self.drop(self.state_embed(state))[:, None]  # (B, 1, d)
        for i, block in enumerate(self.state_blocks):
            x = block.step(x, buf[f"state{i}.k"], buf[f"state{i}.v"], slots)
        u_s = self.ln_state(x)
        # the query s_t meets keys s_0..s_{t-1} and values u^r_0..u^r_{t-1}: h_{t-1}
        h = u_s
        for i, block in enumerate(self.cross_blocks):
            h = block.step(h, buf[f"cross{i}.k"], buf[f"cross{i}.v"], slots)
        stats = self.head(self.ln_belief(h))[:, 0]  # (B, 2L)
        # only after the query may s_t become a key and rho_t a value (they serve h_t onwards)
        r = self.drop(self.reward_embed(reward_token))[:, None]  # (B, 1, d)
        for i, block in enumerate(self.reward_blocks):
            r = block.step(r, buf[f"reward{i}.k"], buf[f"reward{i}.v"], slots)
        u_r = self.ln_reward(r)
        for i, block in enumerate(self.cross_blocks):
            block.cache_key(u_s, buf[f"cross{i}.k"], slots)
            block.cache_value(u_r, buf[f"cross{i}.v"], slots)
        return stats
