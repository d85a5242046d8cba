"""One query per row and head attending over a key/value cache, fused, on the CPU.

A CRAFT `step` at a long context is bound by reading the keys and values it cached. PyTorch's
CPU `scaled_dot_product_attention` reads them at 1.2-1.7x the cost of one `bmm` of the same
bytes in float32 and, on a CPU without bfloat16 arithmetic (AVX2), 2-3x slower again in
bfloat16, where half the bytes should make it faster. This kernel makes one pass over the keys
and one over the values of each row and head, converts bfloat16 to float32 as it reads (a
shift: bfloat16 is float32's upper half), and keeps the query, the scores, the softmax and the
weighted sum in float32, so a bfloat16 cache costs half a float32 one and rounds only what it
stores.

    attend = CachedAttention(kv)  # kv (R, H, 2, C, hd): a cache buffer, read in place
    out = attend(q, lengths)      # q (R, H, hd), lengths (R,) -> (R, H, hd)

It is compiled by numba for the host's CPU at its first call with each cache dtype (about a
second, then cached on disk beside this module or in numba's user cache).
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import types
from numba.extending import intrinsic, overload
from torch import Tensor

# reassociation lets LLVM vectorise the dot products and sums; no "nnan"/"ninf": the scores
# must stay IEEE (a -inf or NaN would be a bug to see, not to optimise away)
_FAST = {"reassoc", "contract", "nsz", "arcp"}


@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _exp_shifted_(scores, length, top, bits):  # pragma: no cover (compiled)
    """scores[:length] <- exp(scores - top), returning their sum: Cephes' expf (n = round(x /
    ln 2), 2^n built from its bits, a degree-5 polynomial of the remainder; within 3e-7 of
    exp relative), in loops LLVM vectorises, where a call of expf per score is not (9x
    faster here). Below e^-87 (1e-38 of the largest weight) a weight stays at e^-87."""
    two_to_n = bits.view(np.float32)
    for t in range(length):
        x = max(scores[t] - top, np.float32(-87.0))
        n = np.floor(x * np.float32(1.44269504088896341) + np.float32(0.5))
        r = x - n * np.float32(0.693359375) - n * np.float32(-2.12194440e-4)
        p = np.float32(1.9875691500e-4)
        p = p * r + np.float32(1.3981999507e-3)
        p = p * r + np.float32(8.3334519073e-3)
        p = p * r + np.float32(4.1665795894e-2)
        p = p * r + np.float32(1.6666665459e-1)
        p = p * r + np.float32(5.0000001201e-1)
        scores[t] = p * r * r + r + np.float32(1.0)
        bits[t] = np.int32(n + np.float32(127.0)) << 23
    total = np.float32(0.0)
    for t in range(length):
        e = scores[t] * two_to_n[t]
        scores[t] = e
        total += e
    return total


@intrinsic
def _bfloat16_bits_as_float32(typingctx, bits):  # pragma: no cover (compiled)
    """A bfloat16's bits (uint16) as the float32 they are the upper half of: widened, shifted
    and reinterpreted in registers, so that LLVM vectorises a loop of them (a store of the
    widened bits and a load of their float32 view cost 10-15% of a bfloat16 attention)."""
    if bits != types.uint16:
        return None

    def codegen(context, builder, signature, args):
        wide = builder.zext(args[0], context.get_value_type(types.uint32))
        upper = builder.shl(wide, context.get_constant(types.uint32, 16))
        return builder.bitcast(upper, context.get_value_type(types.float32))
    return types.float32(types.uint16), codegen


def _element(row, j):  # pragma: no cover (numba's overload below)
    """A cache row's element j as float32: float32 as it is, bfloat16 (its bits) widened."""


@overload(_element, inline="always")
def _element_for(row, j):  # pragma: no cover (compiled)
    if row.dtype == types.uint16:
        return lambda row, j: _bfloat16_bits_as_float32(row[j])
    return lambda row, j: row[j]


# `fused_step._craft_step` compiles this kernel into its own, and numba's disk cache keys a
# kernel by its own file only: after editing this one, touch fused_step.py (or remove its
# __pycache__/*.nbi) so that the fused step is compiled again
@numba.njit(fastmath=_FAST, nogil=True, cache=True)
def _attend(q, kv, lengths, heads, scale, out):  # pragma: no cover (compiled)
    # q (N, hd) float32, kv (N, 2, C, hd) float32 or uint16 (the bits of bfloat16), lengths
    # (N // heads,), out (N, hd) float32; compiled once per kv dtype
    n_rows, hd = q.shape
    scores = np.empty(kv.shape[2], np.float32)
    exp_bits = np.empty(kv.shape[2], np.int32)
    acc = np.empty(hd, np.float32)
    for n in range(n_rows):
        length = lengths[n // heads]
        qn, keys, values = q[n], kv[n, 0], kv[n, 1]
        top = np.float32(-3.0e38)
        for t in range(length):
            key = keys[t]
            s = np.float32(0.0)
            for j in range(hd):
                s += qn[j] * _element(key, j)
            s *= scale
            scores[t] = s
            top = max(top, s)
        total = _exp_shifted_(scores, length, top, exp_bits)
        acc[:] = 0.0
        for t in range(length):
            p, value = scores[t], values[t]
            for j in range(hd):
                acc[j] += p * _element(value, j)
        inv = np.float32(1.0) / total if length > 0 else np.float32(0.0)
        for j in range(hd):
            out[n, j] = acc[j] * inv


class CachedAttention:
    """softmax(q k^T * scale) v for one query per row and head over the first slots of a
    key/value cache buffer, on the CPU: a buffer kv (R, H, 2, C, hd), float32 or bfloat16 and
    contiguous, keys at [:, :, 0] and values at [:, :, 1]. Made once per buffer: it reads the
    buffer in place (later writes to it show) and keeps its query, output and lengths
    buffers, so a call costs the kernel and a copy of the query (a few microseconds).

        attend = CachedAttention(kv)
        out = attend(q, lengths)  # q (R, H, hd); lengths (R,) int64 or one int -> (R, H, hd)

    Row r reads slots 0..lengths[r]-1 (at most C; a row of length 0 gives zeros). The output,
    float32, equals `scaled_dot_product_attention` of the same float32 numbers within float32
    rounding; it is a buffer that the next call overwrites.
    """

    def __init__(self, kv: Tensor, scale: float | None = None):
        if kv.device.type != "cpu" or kv.dim() != 5 or kv.shape[2] != 2:
            raise ValueError("kv must be a CPU tensor (rows, heads, 2, capacity, head_dim), "
                             f"got {tuple(kv.shape)} on {kv.device}")
        if not kv.is_contiguous():
            raise ValueError(f"kv must be contiguous, got strides {kv.stride()}")
        if kv.dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"kv must be float32 or bfloat16, got {kv.dtype}")
        rows, heads, _, capacity, hd = kv.shape
        self.shape, self.capacity = (rows, heads, hd), capacity
        bits = kv.view(torch.uint16) if kv.dtype == torch.bfloat16 else kv
        self._kv = bits.numpy().reshape(rows * heads, 2, capacity, hd)
        self._scale = np.float32(hd ** -0.5 if scale is None else scale)
        self._q, self._out = torch.empty(rows, heads, hd), torch.empty(rows, heads, hd)
        self._lengths = np.empty(rows, np.int64)
        self._args = (self._q.numpy().reshape(rows * heads, hd), self._kv, self._lengths,
                      heads, self._scale, self._out.numpy().reshape(rows * heads, hd))

    def __call__(self, q: Tensor, lengths: np.ndarray | int) -> Tensor:
        if tuple(q.shape) != self.shape:
            raise ValueError(f"q must be (rows, heads, head_dim) = {self.shape}, "
                             f"got {tuple(q.shape)}")
        if isinstance(lengths, np.ndarray):
            if lengths.shape != self._lengths.shape:
                raise ValueError(f"lengths must be ({self.shape[0]},), got {lengths.shape}")
            low, high = lengths.min(), lengths.max()
            self._lengths[:] = lengths
        else:
            low = high = lengths
            self._lengths.fill(lengths)
        if not (0 <= low and high <= self.capacity):
            raise ValueError(f"lengths must be in 0..{self.capacity} (the buffer's slots), "
                             f"got {lengths}")
        self._q.copy_(q)
        _attend(*self._args)
        return self._out
