"""CRAFT: causal transformer encoder-decoder over action-free contexts (paper Section 3.4).

state tokens  s_0 .. s_T   -> embed -> causal self-attention (RoPE) -> u^s_0 .. u^s_T
reward tokens (rho_t, reset_t) -> embed -> causal self-attention (RoPE) -> u^r_0 .. u^r_T
      (`reward_state`: the tokens (rho_t, reset_t, s_t).)
h_i = cross-attention(query u^s_{i+1}; keys u^s_0..u^s_i; values u^r_0..u^r_i)  (RoPE: query
      position i+1, key positions j), then psi(h_i) -> mu, log-variance.
      (`cross_kv = "joint"`: keys and values both from [u^s_j ; u^r_j].)

Output t (the belief for acting at s_t) is h_{t-1}; output 0 is the prior. Incremental
inference keeps keys and values of the three attentions in a per-row cache, see `CraftCache`;
on a CPU its step is one compiled kernel (`craft_model.fused_step`), the batch's rows split
over `step_threads` threads.
"""

from __future__ import annotations

import operator
import warnings
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from craft_model.configuration_craft import CraftConfig
from craft_model.fused_step import FusedStep, FusedWeights, default_step_threads, fused_weights
from craft_model.modeling_belief import BeliefCache, BeliefModel, scale_rewards

CACHE_CHUNK = 256  # first cache capacity; it doubles when full
GRAPH_BUCKET = 512  # on a GPU, steps attend to a multiple of this many slots (one graph each)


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


class RotaryAttention(nn.Module):
    """Multi-head attention whose queries, keys and values may come from different streams."""

    def __init__(self, config: CraftConfig, kv_dim: int | None = None):
        super().__init__()
        d = config.d_model
        kv_dim = kv_dim or d  # the width of what keys and values are projected from
        self.n_heads = config.n_heads
        self.query = nn.Linear(d, d, bias=False)
        self.key = nn.Linear(kv_dim, d, bias=False)
        self.value = nn.Linear(kv_dim, d, bias=False)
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

    def __init__(self, config: CraftConfig, kv_dim: int | None = None):
        super().__init__()
        self.ln_1 = nn.LayerNorm(config.d_model)
        self.attn = RotaryAttention(config, kv_dim)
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


class CrossAttentionBlock(AttentionBlock):
    """The one-step-shifted cross-attention: query at position i+1 (the state stream), keys
    u^s_j and values u^r_j at positions j <= i (both [u^s_j ; u^r_j] with `cross_kv =
    "joint"`). Pre-norm on the query stream; keys and values come already normalised from
    their stacks."""

    def __init__(self, config: CraftConfig):
        joint = config.cross_kv == "joint"
        super().__init__(config, kv_dim=2 * config.d_model if joint else None)
        self.rotary = config.cross_rope

    def forward(self, x: Tensor, keys: Tensor, values: Tensor, rope: RotaryEmbedding) -> Tensor:
        """x (B, T-1, d): queries at positions 1..T-1; keys, values (B, T-1, d | 2d) at
        0..T-2."""
        pos = torch.arange(x.shape[1], device=x.device)[None]  # (1, T-1)
        a = self.attn
        h = self.ln_1(x)
        if self.rotary:
            q, k = a.q(h, rope, pos + 1), a.k(keys, rope, pos)
        else:  # position-free: content alone decides where the query looks
            q, k = a._heads(a.query(h)), a._heads(a.key(keys))
        # a square causal mask over (query i+1, key j) lets query i+1 see keys j <= i
        x = x + a.attend(q, k, a.v(values), is_causal=True)
        return x + self.ffn(self.ln_2(x))


@dataclass
class CraftCache(BeliefCache):
    """Keys and values of every attention layer, one buffer per kind of attention, its
    blocks on the first axis: `self_kv` (n_blocks, 2, B, n_heads, 2, capacity, head_dim)
    holds the self-attention blocks' keys and values (fifth axis) of the state and reward
    streams (second axis); `cross_kv` (n_blocks, B, n_heads, 2, capacity, head_dim) those of
    the cross-attention blocks. Each head's keys and values sit together, as the CPU's fused
    step reads them. Row b holds its context at slots 0..lengths[b]-1; slots beyond are stale
    and masked. Capacity starts at 256 and doubles (or `CraftBelief.reserve`), up to
    max_context_len; a step writes its token in place and attends to a slice of the buffers,
    so it copies no cache."""

    self_kv: Tensor
    cross_kv: Tensor
    # (keys, values) views of each buffer as SDPA reads them, (rows, n_heads, capacity,
    # head_dim); on a CPU the fused step over the buffers; and the step's embedding input
    # (2, B, width) with views of its state and reward parts: made once, not per step
    self_views: list[tuple[Tensor, Tensor]] = field(default_factory=list)
    cross_views: list[tuple[Tensor, Tensor]] = field(default_factory=list)
    fused: FusedStep | None = None
    inputs: tuple[Tensor, Tensor, Tensor] | None = None
    # on a GPU, the bucketed step's CUDA graphs (bucket -> graph, its output) and what they
    # were captured for (packed weights, capacity, memory pool)
    graphs: dict[int, tuple] = field(default_factory=dict)
    graph_key: tuple | None = None

    @property
    def buffers(self) -> list[Tensor]:
        """Every block's buffer, the self-attention blocks' first."""
        return [*self.self_kv, *self.cross_kv]

    @property
    def capacity(self) -> int:
        return self.self_kv.shape[-2]


_VERSION = operator.attrgetter("_version")


def _folded(linear: nn.Linear, norm: nn.LayerNorm | None = None) -> tuple[Tensor, Tensor]:
    """(in, out) weight and (out,) bias of `linear(norm(x))` as an affine map of x normalised
    without the norm's own affine (the LayerNorm's scale and shift go into the linear)."""
    w, b = linear.weight, linear.bias
    if b is None:
        b = w.new_zeros(w.shape[0])
    if norm is not None:
        b = b + w @ norm.bias
        w = w * norm.weight
    return w.t().contiguous(), b


def _stack(pairs: list[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
    """[(w, b), ...] -> (n, in, out), (n, 1, out): one batched matmul for all of them."""
    return torch.stack([w for w, _ in pairs]), torch.stack([b for _, b in pairs])[:, None]


def _padded(w: Tensor, rows: int, cols: int) -> Tensor:
    return F.pad(w, (0, cols - w.shape[-1], 0, rows - w.shape[0]))


def _grown(buf: Tensor, old: int, new: int) -> Tensor:
    """A cache buffer with `new` slots (second-last axis), its first `old` copied."""
    grown = buf.new_zeros(*buf.shape[:-2], new, buf.shape[-1])
    grown[..., :old, :] = buf
    return grown


@dataclass
class _StepWeights:
    """A step's weights packed for few, large operations. The state and reward streams share
    every shape after their embeddings (whose smaller reward side is zero-padded), so they are
    stacked along a first axis of 2 and one batched matmul, norm or SDPA serves both;
    LayerNorm affines are folded into the linears after them; query and key projections sit
    side by side, so that one in-place rotation serves both, their dimensions ordered within
    each head so that RoPE's pairs are adjacent (a complex multiply rotates them; dot products
    of queries and keys, the only use of either, are unchanged by a common permutation);
    weights are (in, out), the layout the CPU matmul reads fastest. Derived data, rebuilt
    whenever a parameter changes: `key` holds a storage address and the sum of the
    parameters' version counters, which every in-place update (an optimiser step,
    `load_state_dict`) increases."""

    sources: list[Tensor]
    key: tuple[int, int]
    embed: tuple[Tensor, Tensor, Tensor, Tensor]  # (2, width, E), (2, 1, E), (2, E, d), (2, 1, d)
    qkv: list[tuple[Tensor, Tensor]]  # per block: (2, d, 3d) [q k v], (2, 1, 3d)
    proj: list[tuple[Tensor, Tensor]]  # (2, d, d), (2, 1, d)
    ffn: list[tuple[Tensor, Tensor, Tensor, Tensor]]  # (2, d, F), (2, 1, F), (2, F, d), (2, 1, d)
    final: tuple[Tensor, Tensor]  # ln_state and ln_reward: scales, shifts (2, 1, d)
    # cross_kv "split": block 0's (3, d, d), (3, 1, d): its query from norm(u^s), keys from
    # u^s, values from u^r; blocks 1..: keys and values (2, d, d), queries (d, d), (d,) from
    # their input. "joint": no cross_qkv; every block's keys and values (2d, 2d) [k v] from
    # [u^s ; u^r], its query from cross_q
    cross_qkv: tuple[Tensor, Tensor] | None
    cross_kv: list[Tensor]
    cross_q: list[tuple[Tensor, Tensor]]
    cross_proj: list[tuple[Tensor, Tensor]]
    cross_ffn: list[tuple[Tensor, Tensor, Tensor, Tensor]]
    head: tuple[Tensor, Tensor]  # ln_belief and psi: (d, 2L), (2L,)
    rot: Tensor  # (max_context_len, head_dim / 2) complex: e^(i position theta_j)
    fused: FusedWeights | None = None  # on a CPU: the same weights as the fused step reads them


def _pairs_adjacent(head_dim: int, n_heads: int, device: torch.device) -> Tensor:
    """Output rows of a query or key projection reordered so that RoPE's pair (j, j + hd/2)
    of every head sits at (2j, 2j + 1)."""
    half = torch.arange(head_dim // 2, device=device)
    within = torch.stack([half, half + head_dim // 2], 1).flatten()  # (hd,)
    return (torch.arange(n_heads, device=device)[:, None] * head_dim + within).flatten()


def _rotate_(x: Tensor, rot: Tensor) -> None:
    """Rotate x (..., head_dim), its pairs adjacent, in place by RoPE: rot broadcastable to
    (..., head_dim / 2), from `_StepWeights.rot`."""
    torch.view_as_complex(x.unflatten(-1, (-1, 2))).mul_(rot)


@dataclass
class _At:
    """Where a step's token goes: the RoPE factors of its position (`rot` for tensors
    (B, H, hd), `rot_s` for the stacked streams), how many slots each attention reads and
    its masks (None: all of them), and how the token is written: at slot `n` of every row
    (an int), at slots `pos` of rows `rows` (rows at different positions), or at the slot
    held by the device tensor `pos` of shape (1,) (no host value: a CUDA graph's replay)."""

    rot: Tensor
    rot_s: Tensor
    self_len: int
    cross_len: int
    self_mask: Tensor | None
    cross_mask: Tensor | None
    n: int | None
    rows: Tensor | None
    pos: Tensor | None

    def write(self, buf: Tensor, kv: Tensor, rows_axis: int) -> None:
        """buf (..., capacity, hd), its rows on axis `rows_axis` <- kv (..., hd), the same
        axes without the capacity."""
        if self.n is not None:
            buf[..., self.n, :] = kv
        elif self.rows is not None:
            rows_first = buf.movedim(rows_axis, 0).movedim(-2, 1)  # (B, capacity, ...)
            rows_first[self.rows, self.pos] = kv.movedim(rows_axis, 0).to(buf.dtype)
        else:
            buf.index_copy_(buf.dim() - 2, self.pos, kv.unsqueeze(-2).to(buf.dtype))


class CraftBelief(BeliefModel):
    """CRAFT belief model ("craft"; "craft-sd" with `decode_state=True`)."""

    config_class = CraftConfig
    caches_keys_values = True
    # How an aligned step (every row at one position) runs on a GPU: "auto" replays one CUDA
    # graph per bucket of positions (GRAPH_BUCKET), "off" runs it op by op. "buckets" runs the
    # graphs' bucketed code without capturing it, on any device: how a CPU tests that path.
    step_graphs = "auto"
    # How a step runs: "auto" on a CPU as one compiled kernel (`craft_model.fused_step`:
    # its attentions one pass over the cache, bfloat16 read as float32), on a GPU op by op
    # (or as CUDA graphs, `step_graphs`); "ops" op by op everywhere, with SDPA: the reference
    # the tests hold the kernel to and `bench/belief_step.py` times it against.
    step_kernel = "auto"
    # Threads of the CPU's fused step, each stepping its share of the rows: None is the cores
    # this process may use, at most 2 (a 2-core machine measured it: `bench/belief_step.py
    # --step-threads`). Its workers sleep between steps, so they take no core from the
    # environment processes while those step.
    step_threads: int | None = None

    def __init__(self, config: CraftConfig):
        super().__init__(config)
        d = config.d_model
        self.state_embed = nn.Sequential(
            nn.Linear(config.state_dim, config.state_embed_dim), nn.ReLU(),
            nn.Linear(config.state_embed_dim, d),
        )
        # reward token: (normalised arrival reward, reset flag[, normalised state])
        self.reward_embed = nn.Sequential(
            nn.Linear(self.reward_width, config.reward_embed_dim), nn.ReLU(),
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

    @property
    def reward_width(self) -> int:
        """The width of a reward token: 2, or 2 + state_dim with `reward_state`."""
        return 2 + self.config.state_dim * self.config.reward_state

    def _encode(self, states: Tensor, reward_tokens: Tensor,
                prev_actions: Tensor | None) -> Tensor:
        x = self.drop(self.state_embed(states))  # (B, T, d)
        for block in self.state_blocks:
            x = block(x, self.rope)
        u_s = self.ln_state(x)
        if self.config.reward_state:
            reward_tokens = torch.cat([reward_tokens, states], -1)  # (B, T, 2 + S)
        r = self.drop(self.reward_embed(reward_tokens))  # (B, T, d)
        for block in self.reward_blocks:
            r = block(r, self.rope)
        u_r = self.ln_reward(r)
        h = u_s[:, 1:]  # (B, T-1, d): h_i starts from its query u^s_{i+1}
        if self.config.cross_kv == "joint":
            keys = values = torch.cat([u_s, u_r], -1)[:, :-1]  # (B, T-1, 2d)
        else:
            keys, values = u_s[:, :-1], u_r[:, :-1]
        for block in self.cross_blocks:
            h = block(h, keys, values, self.rope)
        return self.head(self.ln_belief(h))  # (B, T-1, 2L)

    def _new_cache(self, batch_size: int, kv_dtype: torch.dtype | None) -> CraftCache:
        cfg = self.config
        H, hd = cfg.n_heads, cfg.d_model // cfg.n_heads
        C = min(CACHE_CHUNK, cfg.max_context_len)
        weight = self.head.weight
        cache = CraftCache(
            lengths=torch.zeros(batch_size, dtype=torch.long, device=weight.device),
            self_kv=weight.new_zeros((cfg.n_blocks, 2, batch_size, H, 2, C, hd),
                                     dtype=kv_dtype),
            cross_kv=weight.new_zeros((cfg.n_blocks, batch_size, H, 2, C, hd),
                                      dtype=kv_dtype),
        )
        inputs = weight.new_zeros(2, batch_size, max(cfg.state_dim, self.reward_width))
        cache.inputs = (inputs, inputs[0, :, :cfg.state_dim], inputs[1, :, :self.reward_width])
        self._make_views(cache)
        # a new context is the moment to take up parameters replaced since the last packing
        self.__dict__.pop("_packed", None)
        return cache

    def _make_views(self, cache: CraftCache) -> None:
        # view, not reshape: a copy would not see the step's in-place writes
        _, _, B, H, _, C, hd = cache.self_kv.shape
        cache.self_views = [(buf[:, :, :, 0].view(2 * B, H, C, hd),
                             buf[:, :, :, 1].view(2 * B, H, C, hd)) for buf in cache.self_kv]
        cache.cross_views = [(buf[:, :, 0], buf[:, :, 1]) for buf in cache.cross_kv]
        if cache.self_kv.device.type == "cpu" and self.head.weight.dtype == torch.float32:
            cfg = self.config
            cache.fused = FusedStep(cache.self_kv, cache.cross_kv, H, self.ln_state.eps,
                                    joint=cfg.cross_kv == "joint", cross_rope=cfg.cross_rope,
                                    reward_state=cfg.reward_state)

    def reserve(self, cache: CraftCache, tokens: int) -> None:
        """Make room for `tokens` per row at once (at most max_context_len), so that no later
        step below that grows the buffers: e.g. a whole meta-episode before a rollout."""
        self._grow(cache, min(tokens, self.config.max_context_len), exact=True)

    def _grow(self, cache: CraftCache, needed: int, exact: bool = False) -> None:
        old = cache.capacity
        if needed <= old:
            return
        new = needed if exact else min(max(needed, 2 * old), self.config.max_context_len)
        cache.self_kv = _grown(cache.self_kv, old, new)
        cache.cross_kv = _grown(cache.cross_kv, old, new)
        self._make_views(cache)

    def _step_weights(self) -> _StepWeights:
        """The packed weights, repacked if a parameter changed since they were packed."""
        packed = self.__dict__.get("_packed")
        if packed is not None:
            src = packed.sources
            if packed.key == (src[0].data_ptr(), sum(map(_VERSION, src))):
                return packed
        modules = [self.head, self.state_embed, self.reward_embed, self.state_blocks,
                   self.reward_blocks, self.cross_blocks, self.ln_state, self.ln_reward,
                   self.ln_belief]
        # the input statistics too: the CPU's fused step reads them from the packing
        sources = [p for m in modules for p in m.parameters()] + [
            self.state_mean, self.state_std, self.reward_mean, self.reward_std]
        with torch.no_grad():
            packed = self._pack(sources)
        self.__dict__["_packed"] = packed  # not a submodule or buffer: derived, never saved
        return packed

    def _pack(self, sources: list[Tensor]) -> _StepWeights:
        cfg = self.config
        qkv, proj, ffn = [], [], []
        pairs = _pairs_adjacent(cfg.d_model // cfg.n_heads, cfg.n_heads, self.head.weight.device)
        for blocks in zip(self.state_blocks, self.reward_blocks, strict=True):
            qkv_pairs = []
            for blk in blocks:
                a = blk.attn
                w = torch.cat([a.query.weight[pairs], a.key.weight[pairs], a.value.weight])
                qkv_pairs.append(((w * blk.ln_1.weight).t().contiguous(), w @ blk.ln_1.bias))
            qkv.append(_stack(qkv_pairs))
            proj.append(_stack([_folded(blk.attn.proj) for blk in blocks]))
            ffn.append(_stack([_folded(blk.ffn.net[0], blk.ln_2) for blk in blocks])
                       + _stack([_folded(blk.ffn.net[2]) for blk in blocks]))
        width = max(cfg.state_dim, self.reward_width)
        hidden = max(cfg.state_embed_dim, cfg.reward_embed_dim)
        first = [_folded(seq[0]) for seq in (self.state_embed, self.reward_embed)]
        second = [_folded(seq[2]) for seq in (self.state_embed, self.reward_embed)]
        embed = (torch.stack([_padded(w, width, hidden) for w, _ in first]),
                 torch.stack([_padded(b[None], 1, hidden) for _, b in first]),
                 torch.stack([_padded(w, hidden, cfg.d_model) for w, _ in second]),
                 torch.stack([b[None] for _, b in second]))
        final = (torch.stack([self.ln_state.weight, self.ln_reward.weight])[:, None],
                 torch.stack([self.ln_state.bias, self.ln_reward.bias])[:, None])
        cross_q = [_folded(blk.attn.query, blk.ln_1) for blk in self.cross_blocks]
        cross_q = [(w[:, pairs], b[pairs]) for w, b in cross_q]
        cross_k = [blk.attn.key.weight[pairs].t() for blk in self.cross_blocks]
        if cfg.cross_kv == "joint":
            cross_qkv = None
            cross_kv = [torch.cat([k, blk.attn.value.weight.t()], 1).contiguous()
                        for k, blk in zip(cross_k, self.cross_blocks, strict=True)]
        else:
            c0 = self.cross_blocks[0]
            zero = c0.attn.key.weight.new_zeros(cfg.d_model)
            cross_qkv = _stack([cross_q[0], (cross_k[0], zero), (c0.attn.value.weight.t(), zero)])
            cross_kv = [torch.stack([k, blk.attn.value.weight.t()])
                        for k, blk in zip(cross_k, self.cross_blocks, strict=True)]
        packed = _StepWeights(
            sources=sources, key=(sources[0].data_ptr(), sum(map(_VERSION, sources))),
            embed=embed, qkv=qkv, proj=proj, ffn=ffn, final=final, cross_qkv=cross_qkv,
            cross_kv=cross_kv,
            cross_q=[(w.contiguous(), b) for w, b in cross_q],
            cross_proj=[_folded(blk.attn.proj) for blk in self.cross_blocks],
            cross_ffn=[_folded(blk.ffn.net[0], blk.ln_2) + _folded(blk.ffn.net[2])
                       for blk in self.cross_blocks],
            head=_folded(self.head, self.ln_belief),
            rot=torch.complex(self.rope.cos, self.rope.sin),
        )
        if self.head.weight.device.type == "cpu" and self.head.weight.dtype == torch.float32:
            packed.fused = fused_weights(packed, self.rope.cos, self.rope.sin, self.state_mean,
                                         self.state_std, self.reward_mean, self.reward_std)
        return packed

    @torch.no_grad()
    def step(self, cache: CraftCache, state: Tensor, arrival_reward: Tensor, reset: Tensor,
             action: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """`BeliefModel.step`; on a CPU (`step_kernel = "auto"`) one compiled kernel
        (`FusedStep`) from the raw inputs to mu and std, each row at its own position, the
        rows split over `step_threads` threads (`step_graphs = "buckets"` runs the GPU's
        bucketed code instead, op by op)."""
        fused = self.step_kernel == "auto" and self.step_graphs != "buckets" and \
            cache.fused is not None
        # (no packing for it where the weights are not float32 on the CPU)
        weights = self._step_weights().fused if fused else None
        if weights is None:
            return super().step(cache, state, arrival_reward, reset, action)
        self._check_step(cache, state, arrival_reward, reset)
        threads = self.step_threads or default_step_threads()
        # the kernel normalises what it is given with the statistics of the scaled rewards
        arrival_reward = scale_rewards(arrival_reward, self.config.reward_scale)
        belief = cache.fused(state, arrival_reward, reset, cache.lengths, weights, threads)
        if belief is None:  # a row past the buffers' capacity: nothing was stepped
            self._check_context_len(cache.fused.needed)
            self._grow(cache, cache.fused.needed)
            belief = cache.fused(state, arrival_reward, reset, cache.lengths, weights, threads)
        return belief

    def _step(self, cache: CraftCache, state: Tensor, reward_token: Tensor,
              prev_action: Tensor | None, n_max: int, aligned: bool) -> Tensor:
        # The eval-mode network (no dropout) op by op on packed weights (`_StepWeights`):
        # the state and reward streams go through their self-attention stacks together (one
        # SDPA over both streams' caches), then the cross-attention. Aligned rows (all at
        # position n_max: a rollout) write by slice and attend without masks; rows at
        # different positions (after a per-row `clear`) by index, with masks.
        if torch.is_autocast_enabled(state.device.type):
            # the step's precision is its cache's (kv_dtype); autocast would round the packed
            # weights' products and the residual stream to bf16 as well
            with torch.autocast(state.device.type, enabled=False):
                return self._step(cache, state, reward_token, prev_action, n_max, aligned)
        self._grow(cache, n_max + 1)
        P = self._step_weights()
        _, state_in, reward_in = cache.inputs
        state_in.copy_(state)
        reward_in[:, :2].copy_(reward_token)
        if self.config.reward_state:
            reward_in[:, 2:].copy_(state)
        if aligned and self.step_graphs != "off" and (state.is_cuda
                                                      or self.step_graphs == "buckets"):
            return self._bucketed_step(cache, P, n_max)
        pos = cache.lengths
        if aligned:
            rot = P.rot[n_max]  # (hd/2,): the same for every row and head
            at = _At(rot, rot, n_max + 1, n_max, None, None, n_max, None, None)
        else:
            rot = P.rot[pos][:, None]  # (B, 1, hd/2): over heads
            slots = torch.arange(n_max + 1, device=pos.device)
            self_mask = (slots <= pos[:, None]).repeat(2, 1)[:, None, None]  # (2B, 1, 1, end)
            cross = slots[:n_max] < pos[:, None]  # (B, n_max)
            # rows at position 0 have nothing to attend to; let them see slot 0 to stay
            # finite, the caller replaces their output by the prior
            cross[:, 0] |= pos == 0
            rows = torch.arange(pos.shape[0], device=pos.device)
            # rot[:, None]: also over the stacked query/key axis
            at = _At(rot, rot[:, None], n_max + 1, n_max, self_mask, cross[:, None, None],
                     None, rows, pos)
        if n_max == 0:
            # every row is at its context's first token: the caller uses the prior, but the
            # token's keys and values are cached
            self._forward_step(cache, P, at, cross_attend=False)
            return state.new_zeros(state.shape[0], 2 * self.config.latent_dim)
        return self._forward_step(cache, P, at)

    def _bucketed_step(self, cache: CraftCache, P: _StepWeights, n_max: int) -> Tensor:
        """The aligned step with shapes fixed per bucket of positions: every row's position
        read on the device from `cache.lengths`, written by index, and the attentions over the
        bucket's slots, masked. On a GPU one CUDA graph per bucket replays it (a 5,000-token
        meta-episode reserved at once needs 10; a growing cache recaptures after each
        doubling); on a CPU (`step_graphs = "buckets"`) it runs as is, which is what tests of
        this code path can check there."""
        # (the caller grew the cache to hold position n_max: a bucket never passes its end)
        bucket = min(-(-(n_max + 1) // GRAPH_BUCKET) * GRAPH_BUCKET, cache.capacity)
        if not cache.lengths.is_cuda:
            return self._forward_step(cache, P, self._bucket_at(cache, P, bucket))
        if cache.graph_key is None or cache.graph_key[0] is not P or \
                cache.graph_key[1] != cache.capacity:
            # new weights or reallocated buffers: the graphs read the old addresses
            cache.graphs.clear()
            cache.graph_key = (P, cache.capacity, torch.cuda.graph_pool_handle())
        if bucket not in cache.graphs:
            at = self._bucket_at(cache, P, bucket)
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):  # warm-up run outside the graph, as capture needs
                self._forward_step(cache, P, at)
            torch.cuda.current_stream().wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            try:
                with torch.cuda.graph(graph, pool=cache.graph_key[2]):
                    out = self._forward_step(cache, P, self._bucket_at(cache, P, bucket))
            except RuntimeError as error:  # a kernel this torch cannot capture: op by op
                warnings.warn(f"CRAFT step: CUDA graph capture failed ({error}); stepping "
                              "without graphs", stacklevel=2)
                self.step_graphs = "off"
                return self._forward_step(cache, P, at).clone()
            cache.graphs[bucket] = (graph, out)
        graph, out = cache.graphs[bucket]
        graph.replay()
        return out.clone()

    def _bucket_at(self, cache: CraftCache, P: _StepWeights, bucket: int) -> _At:
        n = cache.lengths[:1]  # (1,): the position of every row, on the device
        slots = torch.arange(bucket, device=n.device)
        # a row at position 0 sees slot 0 in the cross-attention to stay finite; the caller
        # replaces its output by the prior
        cross = (slots < n) | (slots == 0)
        rot = P.rot.index_select(0, n)  # (1, hd/2)
        return _At(rot, rot, bucket, bucket, (slots <= n)[None, None, None],
                   cross[None, None, None], None, None, n)

    @staticmethod
    def _attend(q: Tensor, keys: Tensor, values: Tensor, length: int,
                mask: Tensor | None) -> Tensor:
        """One query per row and head, q (R, H, hd), over the cache's first `length` slots
        (keys and values (R, H, capacity, hd)), `mask` saying which of them each row reads
        (None: all) -> (R, H, hd)."""
        a = F.scaled_dot_product_attention(q.to(keys.dtype).unsqueeze(2), keys[:, :, :length],
                                           values[:, :, :length], attn_mask=mask)
        return a.squeeze(2)

    def _forward_step(self, cache: CraftCache, P: _StepWeights, at: _At,
                      cross_attend: bool = True) -> Tensor:
        """The step's network on the token in `cache.inputs`, at `at`; caches its keys and
        values; returns (B, 2L)."""
        cfg = self.config
        inputs = cache.inputs[0]  # (2, B, width), zero-padded
        B, d, H = inputs.shape[1], cfg.d_model, cfg.n_heads
        hd, eps = d // H, self.ln_state.eps
        w1, b1, w2, b2 = P.embed
        x = torch.baddbmm(b2, torch.baddbmm(b1, inputs, w1).relu_(), w2)  # (2, B, d)
        for i in range(cfg.n_blocks):
            buf, (keys, values) = cache.self_kv[i], cache.self_views[i]
            y = torch.baddbmm(P.qkv[i][1], F.layer_norm(x, (d,), eps=eps), P.qkv[i][0])
            _rotate_(y[..., :2 * d].view(2, B, 2, H, hd), at.rot_s)  # queries and keys
            at.write(buf, y[..., d:].view(2, B, 2, H, hd).transpose(2, 3), rows_axis=1)
            a = self._attend(y[..., :d].view(2 * B, H, hd), keys, values, at.self_len,
                             at.self_mask)  # (2B, H, hd)
            x = x + torch.baddbmm(P.proj[i][1], a.reshape(2, B, d).to(x.dtype), P.proj[i][0])
            w1, b1, w2, b2 = P.ffn[i]
            g = F.gelu(torch.baddbmm(b1, F.layer_norm(x, (d,), eps=eps), w1))
            x = x + torch.baddbmm(b2, g, w2)
        u = torch.addcmul(P.final[1], F.layer_norm(x, (d,), eps=eps), P.final[0])  # u^s, u^r
        # s_t becomes a key and rho_t a value of every cross-attention at slot t; the query
        # at t reads slots < t only (h_{t-1}), so writing them first changes nothing
        if P.cross_qkv is None:  # joint: keys and values from [u^s_t ; u^r_t]
            q0, memory = None, torch.cat([u[0], u[1]], -1)  # (B, 2d)
            for i in range(cfg.n_blocks):
                kv = torch.mm(memory, P.cross_kv[i]).view(B, 2, H, hd).transpose(0, 1)
                if cfg.cross_rope:
                    _rotate_(kv[0], at.rot)
                at.write(cache.cross_kv[i], kv.permute(1, 2, 0, 3), rows_axis=0)
        else:
            qkv = torch.baddbmm(P.cross_qkv[1],
                                torch.cat([F.layer_norm(u[:1], (d,), eps=eps), u]),
                                P.cross_qkv[0])  # (3, B, d): block 0's query, keys, values
            if cfg.cross_rope:
                _rotate_(qkv[:2].view(2, B, H, hd), at.rot)
            q0 = qkv[0]
            for i in range(cfg.n_blocks):
                kv = qkv[1:] if i == 0 else torch.bmm(u, P.cross_kv[i])
                kv = kv.view(2, B, H, hd)
                if i > 0 and cfg.cross_rope:
                    _rotate_(kv[0], at.rot)
                at.write(cache.cross_kv[i], kv.permute(1, 2, 0, 3), rows_axis=0)
        if not cross_attend:
            return u[0]
        h = u[0]
        for i in range(cfg.n_blocks):
            keys, values = cache.cross_views[i]
            if i == 0 and q0 is not None:
                q = q0
            else:
                q = torch.addmm(P.cross_q[i][1], F.layer_norm(h, (d,), eps=eps),
                                P.cross_q[i][0])
                if cfg.cross_rope:
                    _rotate_(q.view(B, H, hd), at.rot)
            a = self._attend(q.view(B, H, hd), keys, values, at.cross_len,
                             at.cross_mask)  # (B, H, hd)
            h = h + torch.addmm(P.cross_proj[i][1], a.reshape(B, d).to(h.dtype),
                                P.cross_proj[i][0])
            w1, b1, w2, b2 = P.cross_ffn[i]
            g = F.gelu(torch.addmm(b1, F.layer_norm(h, (d,), eps=eps), w1))
            h = h + torch.addmm(b2, g, w2)
        return torch.addmm(P.head[1], F.layer_norm(h, (d,), eps=eps), P.head[0])
