"""The fused CPU attention over a key/value cache against PyTorch's SDPA."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from craft_model.cached_attention import CachedAttention


def sdpa(q, kv, lengths):
    """The reference: SDPA of the float32 numbers, each row masked to its first slots."""
    R, H, _, C, hd = kv.shape
    mask = torch.arange(C)[None, :] < torch.as_tensor(lengths)[:, None]  # (R, C)
    kv32 = kv.float()
    out = F.scaled_dot_product_attention(q[:, :, None], kv32[:, :, 0], kv32[:, :, 1],
                                          attn_mask=mask[:, None, None])
    return out[:, :, 0]


def random_case(dtype, rows=3, heads=2, capacity=40, hd=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(rows, heads, hd, generator=g) * 2
    kv = (torch.randn(rows, heads, 2, capacity, hd, generator=g) * 2).to(dtype)
    return q, kv


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_equals_sdpa_of_the_stored_numbers_with_a_length_per_row(dtype):
    q, kv = random_case(dtype)
    lengths = np.array([1, 17, 40], np.int64)  # one slot, some, all of the capacity
    out = CachedAttention(kv)(q, lengths)
    assert out.dtype == torch.float32 and out.shape == q.shape
    # a bfloat16 cache is read exactly (float32's upper half), so against SDPA of its values
    # in float32 only float32 rounding remains
    torch.testing.assert_close(out, sdpa(q, kv, lengths), rtol=0, atol=2e-6)


def test_one_length_for_every_row_and_its_own_scale():
    q, kv = random_case(torch.float32)
    expected = sdpa(q * 0.5 * 8 ** 0.5, kv, [25] * 3)  # SDPA's own scale is 1/sqrt(hd)
    torch.testing.assert_close(CachedAttention(kv, scale=0.5)(q, 25), expected, rtol=0,
                               atol=2e-6)


def test_slots_past_a_rows_length_are_not_read():
    q, kv = random_case(torch.float32)
    attend = CachedAttention(kv)
    before = attend(q, np.array([5, 5, 5], np.int64)).clone()
    kv[:, :, :, 5:] = 1e4  # huge keys and values after the rows' slots
    after = attend(q, np.array([5, 5, 5], np.int64))
    assert torch.equal(before, after)


def test_a_row_of_length_zero_gives_zeros():
    q, kv = random_case(torch.float32)
    out = CachedAttention(kv)(q, np.array([0, 3, 3], np.int64))
    assert torch.equal(out[0], torch.zeros_like(out[0])) and out[1:].abs().sum() > 0


def test_it_reads_the_buffer_in_place_and_sees_later_writes():
    q, kv = random_case(torch.bfloat16)
    attend = CachedAttention(kv)
    before = attend(q, 10).clone()
    kv[:, :, 1, :10] += 1.0  # new values, written in place after it was made
    after = attend(q, 10)
    torch.testing.assert_close(after, sdpa(q, kv, [10] * 3), rtol=0, atol=2e-6)
    assert not torch.allclose(before, after)


def test_rejects_what_it_cannot_read():
    q, kv = random_case(torch.float32)
    with pytest.raises(ValueError, match="float32 or bfloat16, got torch.float16"):
        CachedAttention(kv.half())
    with pytest.raises(ValueError, match="must be contiguous"):
        CachedAttention(kv.transpose(0, 1))
    with pytest.raises(ValueError, match="rows, heads, 2, capacity, head_dim"):
        CachedAttention(kv[:, :, :1])
    attend = CachedAttention(kv)
    with pytest.raises(ValueError, match=r"lengths must be in 0..40 \(the buffer's slots\)"):
        attend(q, 41)
    with pytest.raises(ValueError, match="lengths must be in 0..40"):
        attend(q, np.array([1, -1, 2], np.int64))
    with pytest.raises(ValueError, match=r"lengths must be \(3,\)"):
        attend(q, np.array([1, 2], np.int64))
    with pytest.raises(ValueError, match=r"q must be \(rows, heads, head_dim\) = \(3, 2, 8\)"):
        attend(q[:, :1], 4)
