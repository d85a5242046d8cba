"""The CPU's fused CRAFT step (`craft_model.fused_step`) against the same step op by op."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from craft_model import arrival_rewards, build_belief, fused_step

S = 5


def belief_with(**sizes):
    torch.manual_seed(0)
    # batch 5 and FFN 33: the kernel's four-row and two-weight-row blocks both have remainders
    sizes = {"d_model": 16, "n_heads": 2, "state_embed_dim": 8, "reward_embed_dim": 4,
             "ffn_dim": 33, "latent_dim": 3, **sizes}
    belief = build_belief("craft", S, 2, **sizes).eval()
    belief.set_normalization(torch.linspace(-1, 1, S), torch.linspace(0.5, 2, S), 0.2, 1.5)
    return belief


def frames(B: int, T: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(B, T, S, generator=g).cumsum(1) * 0.1
    resets = torch.rand(B, T, generator=g) < 1 / 40
    resets[:, 0] = True
    return states, arrival_rewards(torch.rand(B, T, generator=g), resets), resets


def stepped(belief, kernel, kv_dtype, states, rho, resets, cache=None, clear_at=None):
    """(mu, std) (B, T, L) of steps run by `kernel`, and the cache."""
    belief.step_kernel = kernel
    B, T, _ = states.shape
    cache = belief.start(B, kv_dtype=kv_dtype) if cache is None else cache
    out = []
    for t in range(T):
        if clear_at is not None and t == clear_at:
            belief.clear(cache, torch.arange(B) % 2 == 0)  # rows at different positions after
        out.append(torch.cat(belief.step(cache, states[:, t], rho[:, t], resets[:, t]), -1))
    belief.step_kernel = "auto"
    return torch.stack(out, 1), cache


@pytest.mark.parametrize("kv_dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("sizes", [{}, {"cross_kv": "joint"},
                                   {"n_blocks": 2, "cross_rope": False},
                                   {"n_blocks": 2, "cross_kv": "joint"}])
def test_fused_step_runs_on_a_cpu_and_equals_the_step_op_by_op(monkeypatch, kv_dtype, sizes):
    calls = []
    kernel = fused_step._craft_step

    def counted(*args):
        calls.append(args[5].dtype)  # the self-attention cache's
        return kernel(*args)

    monkeypatch.setattr(fused_step, "_craft_step", counted)
    belief = belief_with(**sizes)
    # 270 steps: past the first capacity (256), so the fused step also grows the cache; a
    # per-row clear at 130 puts the rows at different positions
    states, rho, resets = frames(5, 270)
    fused, fused_cache = stepped(belief, "auto", kv_dtype, states, rho, resets, clear_at=130)
    # every step ran the kernel once, but the one that found the cache full (twice)
    assert len(calls) == 271 and set(calls) == {np.dtype(np.uint16 if kv_dtype == torch.bfloat16
                                                         else np.float32)}
    calls.clear()
    ops, ops_cache = stepped(belief, "ops", kv_dtype, states, rho, resets, clear_at=130)
    assert not calls
    atol = 1e-5 if kv_dtype == torch.float32 else 5e-3
    torch.testing.assert_close(fused, ops, rtol=0, atol=atol)
    # the same cache, read by either: the positions, and every key and value (in bfloat16
    # also within one unit of its last place, as a difference may round either way)
    assert torch.equal(fused_cache.lengths, ops_cache.lengths)
    rtol = 0 if kv_dtype == torch.float32 else 2 ** -7
    for a, b in zip(fused_cache.buffers, ops_cache.buffers, strict=True):
        torch.testing.assert_close(a.float(), b.float(), rtol=rtol, atol=atol)


def test_the_two_kernels_interchange_within_a_context():
    belief = belief_with()
    states, rho, resets = frames(3, 60)
    ops, _ = stepped(belief, "ops", None, states, rho, resets)
    first, cache = stepped(belief, "ops", None, states[:, :25], rho[:, :25], resets[:, :25])
    second, _ = stepped(belief, "auto", None, states[:, 25:], rho[:, 25:], resets[:, 25:],
                        cache=cache)
    torch.testing.assert_close(torch.cat([first, second], 1), ops, rtol=0, atol=1e-5)


def test_fused_step_follows_new_statistics_and_weights():
    belief = belief_with()
    states, rho, resets = frames(3, 20)
    stepped(belief, "auto", None, states, rho, resets)  # packed with the first statistics
    belief.set_normalization(torch.linspace(1, 2, S), torch.linspace(2, 3, S), -0.5, 0.3)
    with torch.no_grad():
        belief.cross_blocks[0].ffn.net[0].weight.mul_(1.5)
    fused, _ = stepped(belief, "auto", None, states, rho, resets)
    ops, _ = stepped(belief, "ops", None, states, rho, resets)
    torch.testing.assert_close(fused, ops, rtol=0, atol=1e-5)
    mu, std = belief.infer(states, rho, resets)
    torch.testing.assert_close(fused, torch.cat([mu, std], -1), rtol=0, atol=1e-5)


def test_fused_step_refuses_a_context_past_max_context_len():
    belief = belief_with(max_context_len=8)
    cache = belief.start(2)
    state, reward, reset = torch.zeros(2, S), torch.zeros(2), torch.ones(2, dtype=torch.bool)
    for _ in range(8):
        belief.step(cache, state, reward, reset)
    with pytest.raises(ValueError, match="context of 9 tokens exceeds max_context_len=8"):
        belief.step(cache, state, reward, reset)
    assert cache.lengths.tolist() == [8, 8]  # nothing stepped


@pytest.mark.parametrize("rows", [1, 3, 4, 5, 9])
@pytest.mark.parametrize("outputs", [1, 7, 8])
def test_affine_equals_a_matmul(rows, outputs):
    g = np.random.default_rng(rows * 10 + outputs)
    x = g.normal(size=(rows, 13)).astype(np.float32)
    w = g.normal(size=(outputs, 13)).astype(np.float32)
    b = g.normal(size=outputs).astype(np.float32)
    out = np.empty((rows, outputs), np.float32)
    fused_step._affine(x, w, b, out, False)
    np.testing.assert_allclose(out, x @ w.T + b, rtol=0, atol=1e-5)
    start = out.copy()
    fused_step._affine(x, w, b, out, True)
    np.testing.assert_allclose(out, start + x @ w.T + b, rtol=0, atol=1e-5)


def test_gelu_equals_torchs_exact_gelu():
    x = torch.linspace(-12, 12, 20_001)[None]
    ours = x.numpy().copy()
    fused_step._gelu_(ours)
    np.testing.assert_allclose(ours, F.gelu(x).numpy(), rtol=0, atol=1e-6)


def test_a_bfloat16_cache_stores_what_torch_rounds_to():
    g = torch.Generator().manual_seed(0)
    values = torch.cat([torch.randn(2000, generator=g) * 10,
                        torch.tensor([1 + 2 ** -8, 1 + 3 * 2 ** -8, -(1 + 2 ** -8), 0.0, -0.0,
                                      float("inf"), -float("inf"), 3e38, 1e-40]),
                        torch.randint(0, 2 ** 16, (64,), generator=g).float() * 2 ** -23])
    n = values.shape[0]
    buf = np.zeros((1, 1, 2, 1, n), np.uint16)  # (rows, heads, keys/values, slots, head_dim)
    row = values.numpy()[None]
    fused_step._write(buf, 0, np.zeros(1, np.int64), row, -row)
    expected = values.to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    np.testing.assert_array_equal(buf[0, 0, 0, 0], expected)
    np.testing.assert_array_equal(buf[0, 0, 1, 0],
                                  (-values).to(torch.bfloat16).view(torch.int16).numpy()
                                  .view(np.uint16))
    nan = np.full((1, 4), np.nan, np.float32)
    buf = np.zeros((1, 1, 2, 1, 4), np.uint16)
    fused_step._write(buf, 0, np.zeros(1, np.int64), nan, nan)
    assert torch.from_numpy(buf.view(np.int16)).view(torch.bfloat16).float().isnan().all()
