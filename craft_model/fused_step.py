"""The whole CRAFT step on a CPU as one compiled kernel.

A step's fixed-size work (embeddings, projections, RoPE of one position, norms, feed-forwards,
the head) is a few dozen small operations on a batch of a few rows. Run op by op in PyTorch it
costs several times the time its weights take to read: each matmul packs its weight matrix
before it multiplies four rows by it, and each operation costs its dispatch. Here the whole
step is one numba call: every linear map reads its (out, in) weights once, four rows of input
by two of weights at a time (`_affine`), and the attentions over the cache are
`cached_attention`'s kernel, on the cache in place.

    # once per set of buffers:
    step = FusedStep(self_kv, cross_kv, heads, eps, joint, cross_rope, reward_state)
    mu, std = step(state, arrival_reward, reset, lengths, weights)

It computes what `BeliefModel.step` and `CraftBelief._forward_step` compute op by op
(normalising the inputs, the network on the same packed, folded weights, the prior at a
context's first frame), writes the same cache and advances the cache's lengths, so the two
interchange within a context. Its rows are independent, so that threads step ranges of them
at once (`threads`; `CraftBelief.step_threads`). Compiled for the host at first use (about
20 s for a float32 cache, 8 s for bfloat16, on a 2-core machine), then cached on disk.
"""

from __future__ import annotations

import functools
import math
import os
import queue
import threading
from typing import NamedTuple

import numba
import numpy as np
import torch
from numba import types
from numba.extending import overload
from torch import Tensor

from craft_model.cached_attention import _FAST, _attend


class FusedWeights(NamedTuple):
    """A step's weights as the kernel reads them: float32 numpy arrays, linear maps (out, in),
    biases (out,), blocks stacked on a first axis (nb), the state and reward streams on the
    next (2). LayerNorm affines are folded into the linears after them, except the streams'
    final norms (`final_w`, `final_b`), whose outputs are the cross-attention's inputs. The
    input statistics last: views of the model's own buffers."""

    embed_w1: np.ndarray  # (2, E, width)
    embed_b1: np.ndarray  # (2, E)
    embed_w2: np.ndarray  # (2, d, E)
    embed_b2: np.ndarray  # (2, d)
    qkv_w: np.ndarray  # (nb, 2, 3d, d): [queries keys values], RoPE's pairs adjacent
    qkv_b: np.ndarray  # (nb, 2, 3d)
    proj_w: np.ndarray  # (nb, 2, d, d)
    proj_b: np.ndarray  # (nb, 2, d)
    ffn_w1: np.ndarray  # (nb, 2, F, d)
    ffn_b1: np.ndarray  # (nb, 2, F)
    ffn_w2: np.ndarray  # (nb, 2, d, F)
    ffn_b2: np.ndarray  # (nb, 2, d)
    final_w: np.ndarray  # (2, d)
    final_b: np.ndarray  # (2, d)
    cross_q_w: np.ndarray  # (nb, d, d)
    cross_q_b: np.ndarray  # (nb, d)
    cross_k_w: np.ndarray  # (nb, d, kv_in): kv_in d (keys from u^s) or 2d ([u^s ; u^r])
    cross_v_w: np.ndarray  # (nb, d, kv_in): values from u^r or [u^s ; u^r]
    cross_proj_w: np.ndarray  # (nb, d, d)
    cross_proj_b: np.ndarray  # (nb, d)
    cross_ffn_w1: np.ndarray  # (nb, F, d)
    cross_ffn_b1: np.ndarray  # (nb, F)
    cross_ffn_w2: np.ndarray  # (nb, d, F)
    cross_ffn_b2: np.ndarray  # (nb, d)
    head_w: np.ndarray  # (2L, d)
    head_b: np.ndarray  # (2L,)
    cos: np.ndarray  # (max_context_len, head_dim / 2): RoPE's factors by position
    sin: np.ndarray
    zeros: np.ndarray  # (d,): the bias of the biasless cross keys and values
    state_mean: np.ndarray  # (S,)
    state_std: np.ndarray  # (S,)
    reward_mean: np.ndarray  # (1,)
    reward_std: np.ndarray  # (1,)


# -- the kernel's parts ---------------------------------------------------------------------------

@numba.njit(fastmath=_FAST, nogil=True, cache=True, inline="always")
def _put(out, m, n, value, add):  # pragma: no cover (compiled)
    if n < out.shape[1]:
        if add:
            out[m, n] += value
        else:
            out[m, n] = value


@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _affine_row(x, w, b, out, add):  # pragma: no cover (compiled)
    """out (N,) <- x (K,) @ w (N, K)^T + b, or += that: four weight rows at a time."""
    N, K = w.shape
    last = N - 1
    for n in range(0, N, 4):
        wa, wb = w[n], w[min(n + 1, last)]
        wc, wd = w[min(n + 2, last)], w[min(n + 3, last)]
        s0 = s1 = s2 = s3 = np.float32(0.0)
        for k in range(K):
            a = x[k]
            s0 += a * wa[k]
            s1 += a * wb[k]
            s2 += a * wc[k]
            s3 += a * wd[k]
        for j, r in enumerate((s0, s1, s2, s3)):
            if n + j < N:
                out[n + j] = out[n + j] + r + b[n + j] if add else r + b[n + j]


@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _affine(x, w, b, out, add):  # pragma: no cover (compiled)
    """out (M, N) <- x (M, K) @ w (N, K)^T + b (N,), or out += that with `add`: eight dot
    products at a time, which LLVM vectorises (four rows of x by two rows of w; the last rows
    of x two by four, a single row one by four), so that each weight is read once per four rows (or
    once, for fewer) and each row of x once per two or four weight rows. Weight rows past N
    are computed on the last one and not kept."""
    M, K = x.shape
    N = w.shape[0]
    last = N - 1
    m = 0
    while m + 4 <= M:
        x0, x1, x2, x3 = x[m], x[m + 1], x[m + 2], x[m + 3]
        for n in range(0, N, 2):
            wa, wb = w[n], w[min(n + 1, last)]
            s0 = s1 = s2 = s3 = t0 = t1 = t2 = t3 = np.float32(0.0)
            for k in range(K):
                ca, cb = wa[k], wb[k]
                s0 += x0[k] * ca
                s1 += x1[k] * ca
                s2 += x2[k] * ca
                s3 += x3[k] * ca
                t0 += x0[k] * cb
                t1 += x1[k] * cb
                t2 += x2[k] * cb
                t3 += x3[k] * cb
            ba, bb = b[n], b[min(n + 1, last)]
            _put(out, m, n, s0 + ba, add)
            _put(out, m + 1, n, s1 + ba, add)
            _put(out, m + 2, n, s2 + ba, add)
            _put(out, m + 3, n, s3 + ba, add)
            _put(out, m, n + 1, t0 + bb, add)
            _put(out, m + 1, n + 1, t1 + bb, add)
            _put(out, m + 2, n + 1, t2 + bb, add)
            _put(out, m + 3, n + 1, t3 + bb, add)
        m += 4
    if m + 1 == M:
        _affine_row(x[m], w, b, out[m], add)
        return
    while m < M:  # two rows at a time (an odd last one computed twice, kept once)
        x0, x1 = x[m], x[min(m + 1, M - 1)]
        for n in range(0, N, 4):
            wa, wb = w[n], w[min(n + 1, last)]
            wc, wd = w[min(n + 2, last)], w[min(n + 3, last)]
            s0 = s1 = s2 = s3 = t0 = t1 = t2 = t3 = np.float32(0.0)
            for k in range(K):
                a0, a1 = x0[k], x1[k]
                s0 += a0 * wa[k]
                s1 += a0 * wb[k]
                s2 += a0 * wc[k]
                s3 += a0 * wd[k]
                t0 += a1 * wa[k]
                t1 += a1 * wb[k]
                t2 += a1 * wc[k]
                t3 += a1 * wd[k]
            bs = (b[n], b[min(n + 1, last)], b[min(n + 2, last)], b[min(n + 3, last)])
            _put(out, m, n, s0 + bs[0], add)
            _put(out, m, n + 1, s1 + bs[1], add)
            _put(out, m, n + 2, s2 + bs[2], add)
            _put(out, m, n + 3, s3 + bs[3], add)
            if m + 1 < M:
                _put(out, m + 1, n, t0 + bs[0], add)
                _put(out, m + 1, n + 1, t1 + bs[1], add)
                _put(out, m + 1, n + 2, t2 + bs[2], add)
                _put(out, m + 1, n + 3, t3 + bs[3], add)
        m += 2


@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _normalise(x, eps, out):  # pragma: no cover (compiled)
    """out (M, d) <- each row of x (M, d) minus its mean, over its standard deviation (a
    LayerNorm without its affine, as torch computes it: the biased variance)."""
    M, d = x.shape
    for m in range(M):
        xm = x[m]
        mean = np.float32(0.0)
        for j in range(d):
            mean += xm[j]
        mean /= np.float32(d)
        var = np.float32(0.0)
        for j in range(d):
            c = xm[j] - mean
            var += c * c
        inv = np.float32(1.0) / np.float32(math.sqrt(var / np.float32(d) + eps))
        for j in range(d):
            out[m, j] = (xm[j] - mean) * inv


@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _gelu_(x):  # pragma: no cover (compiled)
    """x (M, F) <- GELU(x) in place, the exact (erf) form torch's default computes, erf as
    Eigen's rational approximation (degree 13 over 8, within 4e-7 of erf; a loop LLVM
    vectorises, where a call of erff per element is not: 2x faster here)."""
    M, F = x.shape
    for m in range(M):
        for j in range(F):
            v = x[m, j]
            z = min(max(v * np.float32(0.7071067811865476), np.float32(-4.0)), np.float32(4.0))
            z2 = z * z
            p = z2 * np.float32(-2.72614225801306e-10) + np.float32(2.77068142495902e-08)
            p = p * z2 + np.float32(-2.10102402082508e-06)
            p = p * z2 + np.float32(-5.69250639462346e-05)
            p = p * z2 + np.float32(-7.34990630326855e-04)
            p = p * z2 + np.float32(-2.95459980854025e-03)
            p = p * z2 + np.float32(-1.60960333262415e-02)
            q = z2 * np.float32(-1.45660718464996e-05) + np.float32(-2.13374055278905e-04)
            q = q * z2 + np.float32(-1.68282697438203e-03)
            q = q * z2 + np.float32(-7.37332916720468e-03)
            q = q * z2 + np.float32(-1.42647390514189e-02)
            x[m, j] = np.float32(0.5) * v * (np.float32(1.0) + p * z / q)


@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _rotate_(v, cos, sin):  # pragma: no cover (compiled)
    """v (n * head_dim,) <- each head's pairs (2j, 2j + 1) rotated by RoPE's angle j: cos, sin
    (head_dim / 2,) of one position."""
    half = cos.shape[0]
    for h in range(v.shape[0] // (2 * half)):
        base = 2 * half * h
        for j in range(half):
            a, b = v[base + 2 * j], v[base + 2 * j + 1]
            v[base + 2 * j] = a * cos[j] - b * sin[j]
            v[base + 2 * j + 1] = a * sin[j] + b * cos[j]


def _store(slot, row):  # pragma: no cover (numba's overload below)
    """A cache slot (hd,) <- row (hd,) float32, in the slot's dtype."""


@overload(_store, inline="always")
def _store_for(slot, row):  # pragma: no cover (compiled)
    if slot.dtype == types.uint16:
        def to_bfloat16(slot, row):
            bits = row.view(np.uint32)
            for j in range(row.shape[0]):
                b = bits[j]
                if (b & np.uint32(0x7FFFFFFF)) > np.uint32(0x7F800000):
                    slot[j] = np.uint16(0x7FC0)  # NaN, as torch rounds it
                else:  # round to nearest, ties to even: what torch's .to(bfloat16) does
                    slot[j] = np.uint16((b + np.uint32(0x7FFF) + ((b >> 16) & np.uint32(1)))
                                        >> 16)
        return to_bfloat16

    def copy(slot, row):
        for j in range(row.shape[0]):
            slot[j] = row[j]
    return copy


@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _write(buf, row_index, pos, keys, values):  # pragma: no cover (compiled)
    """Write each row's keys and values (R, H * head_dim) into buf (R', H, 2, C, head_dim) at
    row `row_index + r`, slot pos[r]."""
    head_dim = buf.shape[4]
    row = np.empty(head_dim, np.float32)  # contiguous, as _store reads its bits
    for r in range(keys.shape[0]):
        for h in range(buf.shape[1]):
            lo = h * head_dim
            row[:] = keys[r, lo:lo + head_dim]
            _store(buf[row_index + r, h, 0, pos[r]], row)
            row[:] = values[r, lo:lo + head_dim]
            _store(buf[row_index + r, h, 1, pos[r]], row)


# -- the step ------------------------------------------------------------------------------------

@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _craft_step(states, rewards, resets, pos, W, self_kv, cross_kv, lo, hi, heads, eps,
                joint, cross_rope, reward_state, mu, std):  # pragma: no cover (compiled)
    # Rows lo..hi-1 of a batch of Bt: states (Bt, S), rewards (Bt,) float32 raw; resets (Bt,)
    # bool; pos (Bt,) int64 each row's position, advanced by one; self_kv, cross_kv: the
    # cache's buffers, (nb, 2Bt, H, 2, C, hd) and (nb, Bt, H, 2, C, hd), float32 or uint16
    # (bfloat16's bits); mu, std (Bt, L) <- the belief. Rows are independent, so that
    # threads may step disjoint ranges at once. Returns 0, or, having changed nothing, the
    # slots the buffers would need for a row whose position is past them (a guard against
    # writing past them: `FusedStep` checks every row before any range steps).
    Bt = cross_kv.shape[1]
    states, rewards, resets, pos = states[lo:hi], rewards[lo:hi], resets[lo:hi], pos[lo:hi]
    mu, std = mu[lo:hi], std[lo:hi]
    B, S = states.shape
    top = 0
    for b in range(B):
        top = max(top, pos[b] + 1)
    if top > self_kv.shape[4]:
        return top
    state_mean, state_std = W.state_mean, W.state_std
    reward_mean, reward_std = W.reward_mean[0], W.reward_std[0]
    inputs = np.zeros((2, B, W.embed_w1.shape[2]), np.float32)  # the tokens, zero-padded
    for b in range(B):
        for j in range(S):
            inputs[0, b, j] = (states[b, j] - state_mean[j]) / state_std[j]
        # a context's first frame starts an episode; an episode's first token has no reward
        start = resets[b] or pos[b] == 0
        inputs[1, b, 0] = np.float32(0.0) if start else (rewards[b] - reward_mean) / reward_std
        inputs[1, b, 1] = np.float32(1.0) if start else np.float32(0.0)
        if reward_state:  # the reward token carries the state it was earned at
            for j in range(S):
                inputs[1, b, 2 + j] = inputs[0, b, j]
    nb, _, d3, d = W.qkv_w.shape
    hd = d // heads
    scale = np.float32(hd ** -0.5)
    E, F = W.embed_w1.shape[1], W.ffn_w1.shape[2]
    x = np.empty((2, B, d), np.float32)  # the two streams' residuals
    xn = np.empty((2, B, d), np.float32)  # normalised
    y = np.empty((2, B, d3), np.float32)  # queries, keys, values
    embedded = np.empty((2, B, E), np.float32)
    hidden = np.empty((2, B, F), np.float32)
    q = np.empty((2 * B * heads, hd), np.float32)
    a = np.empty((2 * B * heads, hd), np.float32)
    lengths = pos + 1  # the token's own slot included
    for s in range(2):
        _affine(inputs[s], W.embed_w1[s], W.embed_b1[s], embedded[s], False)
        for b in range(B):
            for j in range(E):
                embedded[s, b, j] = max(embedded[s, b, j], np.float32(0.0))
        _affine(embedded[s], W.embed_w2[s], W.embed_b2[s], x[s], False)
    for i in range(nb):
        for s in range(2):
            _normalise(x[s], eps, xn[s])
            _affine(xn[s], W.qkv_w[i, s], W.qkv_b[i, s], y[s], False)
            for b in range(B):
                _rotate_(y[s, b, :2 * d], W.cos[pos[b]], W.sin[pos[b]])  # queries and keys
            _write(self_kv[i], s * Bt + lo, pos, y[s, :, d:2 * d], y[s, :, 2 * d:])
            for b in range(B):
                for h in range(heads):
                    q[(s * B + b) * heads + h] = y[s, b, h * hd:(h + 1) * hd]
        C, n = self_kv.shape[4], B * heads
        for s in range(2):
            rows = self_kv[i, s * Bt + lo:s * Bt + hi].reshape(n, 2, C, hd)
            _attend(q[s * n:(s + 1) * n], rows, lengths, heads, scale, a[s * n:(s + 1) * n])
        attended = a.reshape(2, B, d)
        for s in range(2):
            _affine(attended[s], W.proj_w[i, s], W.proj_b[i, s], x[s], True)
            _normalise(x[s], eps, xn[s])
            _affine(xn[s], W.ffn_w1[i, s], W.ffn_b1[i, s], hidden[s], False)
            _gelu_(hidden[s])
            _affine(hidden[s], W.ffn_w2[i, s], W.ffn_b2[i, s], x[s], True)
    u = np.empty((2, B, d), np.float32)  # u^s_t, u^r_t
    for s in range(2):
        _normalise(x[s], eps, u[s])
        for b in range(B):
            for j in range(d):
                u[s, b, j] = u[s, b, j] * W.final_w[s, j] + W.final_b[s, j]
    # s_t becomes a key and rho_t a value of every cross-attention at slot t; the query at t
    # reads slots < t only (h_{t-1}), so writing them first changes nothing
    if joint:
        memory = np.empty((B, 2 * d), np.float32)
        for b in range(B):
            memory[b, :d] = u[0, b]
            memory[b, d:] = u[1, b]
        key_in, value_in = memory, memory
    else:
        key_in, value_in = u[0], u[1]
    keys, values = np.empty((B, d), np.float32), np.empty((B, d), np.float32)
    for i in range(nb):
        _affine(key_in, W.cross_k_w[i], W.zeros, keys, False)
        _affine(value_in, W.cross_v_w[i], W.zeros, values, False)
        if cross_rope:
            for b in range(B):
                _rotate_(keys[b], W.cos[pos[b]], W.sin[pos[b]])
        _write(cross_kv[i], lo, pos, keys, values)
    cross_lengths = np.empty(B, np.int64)
    for b in range(B):
        # a row at position 0 has nothing to attend to: it sees slot 0 to stay finite, and
        # the caller replaces its output by the prior
        cross_lengths[b] = max(pos[b], 1)
    h_t = u[0].copy()  # (B, d): h starts from the query u^s_t
    hn, cq = np.empty((B, d), np.float32), np.empty((B, d), np.float32)
    qc = np.empty((B * heads, hd), np.float32)
    ac = np.empty((B * heads, hd), np.float32)
    for i in range(nb):
        _normalise(h_t, eps, hn)
        _affine(hn, W.cross_q_w[i], W.cross_q_b[i], cq, False)
        for b in range(B):
            if cross_rope:
                _rotate_(cq[b], W.cos[pos[b]], W.sin[pos[b]])
            for h in range(heads):
                qc[b * heads + h] = cq[b, h * hd:(h + 1) * hd]
        C = cross_kv.shape[4]
        rows = cross_kv[i, lo:hi].reshape(B * heads, 2, C, hd)
        _attend(qc, rows, cross_lengths, heads, scale, ac)
        _affine(ac.reshape(B, d), W.cross_proj_w[i], W.cross_proj_b[i], h_t, True)
        _normalise(h_t, eps, hn)
        _affine(hn, W.cross_ffn_w1[i], W.cross_ffn_b1[i], hidden[0], False)
        _gelu_(hidden[0])
        _affine(hidden[0], W.cross_ffn_w2[i], W.cross_ffn_b2[i], h_t, True)
    _normalise(h_t, eps, hn)
    L = mu.shape[1]
    stats = np.empty((B, 2 * L), np.float32)  # mu, log-variance
    _affine(hn, W.head_w, W.head_b, stats, False)
    for b in range(B):
        for j in range(L):  # a context's first frame: the prior, N(0, I)
            mu[b, j] = stats[b, j] if pos[b] > 0 else np.float32(0.0)
            std[b, j] = np.exp(np.float32(0.5) * stats[b, L + j]) if pos[b] > 0 \
                else np.float32(1.0)
        pos[b] += 1
    return 0


class FusedStep:
    """The CRAFT step over one set of cache buffers, as one compiled kernel (CPU only).

        step = FusedStep(self_kv, cross_kv, heads, eps, joint, cross_rope, reward_state)
        mu, std = step(state, arrival_reward, reset, lengths, weights, threads=2)

    `self_kv`: the self-attention blocks' buffer (nb, 2, B, H, 2, C, hd); `cross_kv`: the
    cross-attention blocks' (nb, B, H, 2, C, hd); float32 or bfloat16, contiguous, read and
    written in place (one array each, whatever the depth: one compiled kernel per dtype).

    A call is `BeliefModel.step` on raw inputs: state (B, S), arrival_reward (B,), reset (B,)
    as there; `lengths` (B,) int64, the cache's, advanced by one in place; `weights`: a
    `FusedWeights`. Each row's token goes to slot lengths[b] of every buffer (rows may
    differ); self-attention reads slots 0..lengths[b], cross-attention 0..lengths[b]-1; a row
    at its context's first frame gets the prior. mu and std (B, L) are new tensors. Where a
    row's position is past the buffers' capacity, it changes nothing and returns None, the
    slots needed in `needed`: grow the buffers, and step their new `FusedStep`.

    `threads` > 1 splits the rows into that many contiguous ranges (at most one per row),
    stepped at once: the caller's thread takes the first, `threads - 1` worker threads the
    others (the kernel holds no GIL). Rows read the same weights but disjoint caches, so a
    long context's step, bound by reading its cache, gains nearly the cores it gets. The
    workers sleep between calls (no spinning), so environment processes keep the cores then.
    """

    def __init__(self, self_kv: Tensor, cross_kv: Tensor, heads: int, eps: float,
                 joint: bool, cross_rope: bool, reward_state: bool):
        for buf in (self_kv, cross_kv):
            if buf.device.type != "cpu" or not buf.is_contiguous() or \
                    buf.dtype not in (torch.float32, torch.bfloat16):
                raise ValueError("cache buffers must be contiguous float32 or bfloat16 CPU "
                                 f"tensors, got {buf.dtype} on {buf.device}")
        nb, _, B, H, _, C, hd = self_kv.shape

        def numpy(buf: Tensor, rows: int) -> np.ndarray:
            bits = buf.view(torch.uint16) if buf.dtype == torch.bfloat16 else buf
            return bits.numpy().reshape(nb, rows, H, 2, C, hd)

        self.batch_size, self.capacity = B, C
        self._self_kv, self._cross_kv = numpy(self_kv, 2 * B), numpy(cross_kv, B)
        self._config = (heads, np.float32(eps), joint, cross_rope, reward_state)
        self.needed = 0

    def __call__(self, state: Tensor, arrival_reward: Tensor, reset: Tensor, lengths: Tensor,
                 weights: FusedWeights, threads: int = 1) -> tuple[Tensor, Tensor] | None:
        if threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        B = self.batch_size
        L = weights.head_w.shape[0] // 2
        mu = np.empty((B, L), np.float32)
        std = np.empty((B, L), np.float32)
        pos = lengths.numpy()
        # checked here, not by each range: a range must not step while another refuses
        top = int(pos.max()) + 1 if B else 0
        if top > self.capacity:
            self.needed = top
            return None
        self.needed = 0
        args = (_numpy(state, torch.float32), _numpy(arrival_reward, torch.float32),
                _numpy(reset, torch.bool), pos, weights, self._self_kv, self._cross_kv)
        n = max(min(threads, B), 1)
        ranges = [(B * k // n, B * (k + 1) // n) for k in range(n)]
        if n == 1:
            _craft_step(*args, *ranges[0], *self._config, mu, std)
            return torch.from_numpy(mu), torch.from_numpy(std)
        with _steps_lock:  # steps from other threads wait: each collects its own outcomes
            workers = [_worker(k) for k in range(n - 1)]
            for worker, (lo, hi) in zip(workers, ranges[1:], strict=True):
                worker.submit(_craft_step, *args, lo, hi, *self._config, mu, std)
            try:
                _craft_step(*args, *ranges[0], *self._config, mu, std)
            finally:  # every worker's outcome collected, so that none is left to the next step
                outcomes = [worker.outcome() for worker in workers]
        for ok, error in outcomes:
            if not ok:
                raise error
        return torch.from_numpy(mu), torch.from_numpy(std)


@functools.cache
def default_step_threads() -> int:
    """The fused step's threads where none are asked for: the cores this process may use, at
    most 2."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(2, cores or 1))


class _Worker:
    """A daemon thread that runs the calls put to it one at a time, each outcome collected by
    `outcome()`: (True, its result) or (False, what it raised). Two simple queues: a
    handover costs about 13 us here, against a `ThreadPoolExecutor`'s 22-33 us."""

    def __init__(self):
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._serve, name="craft-step", daemon=True).start()

    def _serve(self) -> None:
        while True:
            fn, args = self._inbox.get()
            try:
                self._outbox.put((True, fn(*args)))
            except BaseException as error:  # noqa: BLE001 (raised again in the caller)
                self._outbox.put((False, error))

    def submit(self, fn, *args) -> None:
        self._inbox.put((fn, args))

    def outcome(self) -> tuple[bool, object]:
        return self._outbox.get()


_workers: list[_Worker] = []  # started as steps first ask for them, kept between steps
_steps_lock = threading.Lock()


def _worker(k: int) -> _Worker:
    while len(_workers) <= k:
        _workers.append(_Worker())
    return _workers[k]


def _forget_workers() -> None:
    # a forked child has none of its parent's threads: its first step starts its own (and
    # a lock that a parent's thread held at the fork is held for ever in the child)
    global _steps_lock
    _workers.clear()
    _steps_lock = threading.Lock()


os.register_at_fork(after_in_child=_forget_workers)


def _numpy(x: Tensor, dtype: torch.dtype) -> np.ndarray:
    """A CPU tensor's numbers as a contiguous numpy array of `dtype` (a view where they are
    already that: the common case costs no copy)."""
    if x.dtype != dtype or x.requires_grad or not x.is_contiguous():
        x = x.detach().to(dtype).contiguous()
    return x.numpy()


def fused_weights(P, rope_cos: Tensor, rope_sin: Tensor, state_mean: Tensor,
                  state_std: Tensor, reward_mean: Tensor, reward_std: Tensor) -> FusedWeights:
    """A `_StepWeights` (its weights (in, out)) as `FusedWeights` (out, in), on the CPU, with
    views of the model's RoPE tables and input statistics (float32 CPU buffers, changed in
    place if at all)."""
    def t(w: Tensor) -> np.ndarray:
        return w.detach().transpose(-1, -2).contiguous().float().numpy()

    def v(b: Tensor) -> np.ndarray:
        return b.detach().contiguous().float().numpy()

    def blocks(pairs, index: int, transpose: bool) -> np.ndarray:
        parts = [(t if transpose else v)(p[index]) for p in pairs]
        return np.ascontiguousarray(np.stack(parts))

    d = P.proj[0][0].shape[-1]
    w1, b1, w2, b2 = P.embed
    if P.cross_qkv is None:  # joint: (2d, 2d) [keys values]
        keys = [w[:, :d] for w in P.cross_kv]
        values = [w[:, d:] for w in P.cross_kv]
    else:
        keys = [w[0] for w in P.cross_kv]
        values = [w[1] for w in P.cross_kv]
    return FusedWeights(
        embed_w1=t(w1), embed_b1=v(b1[:, 0]), embed_w2=t(w2), embed_b2=v(b2[:, 0]),
        qkv_w=blocks(P.qkv, 0, True), qkv_b=blocks([(b[:, 0],) for _, b in P.qkv], 0, False),
        proj_w=blocks(P.proj, 0, True),
        proj_b=blocks([(b[:, 0],) for _, b in P.proj], 0, False),
        ffn_w1=blocks(P.ffn, 0, True), ffn_b1=blocks([(f[1][:, 0],) for f in P.ffn], 0, False),
        ffn_w2=blocks(P.ffn, 2, True), ffn_b2=blocks([(f[3][:, 0],) for f in P.ffn], 0, False),
        final_w=v(P.final[0][:, 0]), final_b=v(P.final[1][:, 0]),
        cross_q_w=blocks(P.cross_q, 0, True), cross_q_b=blocks(P.cross_q, 1, False),
        cross_k_w=np.stack([t(k) for k in keys]), cross_v_w=np.stack([t(w) for w in values]),
        cross_proj_w=blocks(P.cross_proj, 0, True), cross_proj_b=blocks(P.cross_proj, 1, False),
        cross_ffn_w1=blocks(P.cross_ffn, 0, True), cross_ffn_b1=blocks(P.cross_ffn, 1, False),
        cross_ffn_w2=blocks(P.cross_ffn, 2, True), cross_ffn_b2=blocks(P.cross_ffn, 3, False),
        head_w=t(P.head[0]), head_b=v(P.head[1]),
        cos=rope_cos.numpy(), sin=rope_sin.numpy(),
        zeros=np.zeros(d, np.float32),
        state_mean=state_mean.numpy(), state_std=state_std.numpy(),
        reward_mean=reward_mean.view(1).numpy(), reward_std=reward_std.view(1).numpy(),
    )
