"""The CPU's fused CRAFT step (`craft_model.fused_step`) against the same step op by op."""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
import warnings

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
                                   {"n_blocks": 2, "cross_kv": "joint"},
                                   {"reward_state": True},
                                   # the goal recipe's: reward tokens with their state, embedded
                                   # wider than the states (their side of the step is padded)
                                   {"reward_state": True, "reward_embed_dim": 12,
                                    "cross_kv": "joint"}])
def test_fused_step_runs_on_a_cpu_and_equals_the_step_op_by_op(monkeypatch, kv_dtype, sizes):
    calls = []
    kernel = fused_step._craft_step

    def counted(*args):
        calls.append((args[5].dtype, args[7], args[8]))  # the self-attention cache's, rows
        return kernel(*args)

    monkeypatch.setattr(fused_step, "_craft_step", counted)
    belief = belief_with(**sizes)
    belief.step_threads = 2  # rows 0-1 in this thread, 2-4 in a worker
    # 270 steps: past the first capacity (256), so the fused step also grows the cache; a
    # per-row clear at 130 puts the rows at different positions
    states, rho, resets = frames(5, 270)
    fused, fused_cache = stepped(belief, "auto", kv_dtype, states, rho, resets, clear_at=130)
    # every step ran the kernel once per range of rows (a full cache is found before it runs)
    bits = np.dtype(np.uint16 if kv_dtype == torch.bfloat16 else np.float32)
    assert len(calls) == 2 * 270 and set(calls) == {(bits, 0, 2), (bits, 2, 5)}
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


def test_any_number_of_threads_steps_the_same_beliefs_and_cache():
    belief = belief_with()
    states, rho, resets = frames(5, 40)
    runs = {}
    for threads in (1, 2, 3, 8):  # 8: more threads than rows, one row each
        belief.step_threads = threads
        runs[threads] = stepped(belief, "auto", torch.float32, states, rho, resets,
                                clear_at=17)
    (one, one_cache), *others = runs.values()
    for beliefs, cache in others:
        # rows of fewer than four go through other blocks of `_affine`: float32 rounding apart
        torch.testing.assert_close(beliefs, one, rtol=0, atol=1e-5)
        assert torch.equal(cache.lengths, one_cache.lengths)
        for a, b in zip(cache.buffers, one_cache.buffers, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def test_a_workers_error_reaches_the_caller_and_leaves_nothing_behind(monkeypatch):
    belief = belief_with()
    belief.step_threads = 2
    states, rho, resets = frames(4, 3)
    kernel = fused_step._craft_step

    def failing_in_a_worker(*args):
        if args[7] > 0:  # rows past the caller's range
            raise RuntimeError("worker failed")
        return kernel(*args)

    cache = belief.start(4)
    belief.step(cache, states[:, 0], rho[:, 0], resets[:, 0])
    monkeypatch.setattr(fused_step, "_craft_step", failing_in_a_worker)
    with pytest.raises(RuntimeError, match="worker failed"):
        belief.step(cache, states[:, 1], rho[:, 1], resets[:, 1])
    monkeypatch.undo()
    # the next steps collect their own outcomes, not the failed one's
    mu, std = belief.step(belief.start(4), states[:, 0], rho[:, 0], resets[:, 0])
    assert torch.equal(mu, torch.zeros(4, 3)) and torch.equal(std, torch.ones(4, 3))


def test_steps_from_two_threads_at_once_each_wait_for_their_own_workers(monkeypatch):
    belief = belief_with()
    belief.step_threads = 2
    inputs = [frames(4, 1, seed) for seed in (2, 3)]
    pointers = [states[:, 0].data_ptr() for states, _, _ in inputs]
    kernel = fused_step._craft_step
    events, first_in_a_worker = [], threading.Event()

    def slow(*args):
        caller = pointers.index(args[0].ctypes.data)
        if args[7] > 0:  # a worker's rows
            first_in_a_worker.set()
            time.sleep(0.2)
        elif caller == 0:  # the first caller's own rows: it collects after the second's
            time.sleep(0.5)
        out = kernel(*args)
        if args[7] > 0:
            events.append(("worker done", caller))
        return out

    monkeypatch.setattr(fused_step, "_craft_step", slow)
    results = [None, None]

    def run(k: int) -> None:
        states, rho, resets = inputs[k]
        results[k] = belief.step(belief.start(4), states[:, 0], rho[:, 0], resets[:, 0])
        events.append(("returned", k))

    callers = [threading.Thread(target=run, args=(k,)) for k in range(2)]
    callers[0].start()
    assert first_in_a_worker.wait(30)
    callers[1].start()  # while the first caller's worker is busy with its rows
    for caller in callers:
        caller.join()
    for k in range(2):  # no step returned before its own rows were stepped
        assert events.index(("worker done", k)) < events.index(("returned", k))
    assert all(torch.equal(mu, torch.zeros(4, 3)) for mu, _ in results)  # the prior


def _step_in_a_child(belief, states, rho, resets, results) -> None:
    results.put(stepped(belief, "auto", None, states, rho, resets)[0].numpy())


def test_a_forked_child_steps_with_its_own_workers():
    # the workers are threads: a fork's child has none of them, and must not wait on them
    belief = belief_with()
    belief.step_threads = 2
    states, rho, resets = frames(4, 12)
    parent, _ = stepped(belief, "auto", None, states, rho, resets)  # the parent's workers run
    context = mp.get_context("fork")
    results = context.Queue()
    child = context.Process(target=_step_in_a_child, args=(belief, states, rho, resets, results))
    with warnings.catch_warnings():  # Python's warning that a fork copies no threads
        warnings.simplefilter("ignore", DeprecationWarning)
        child.start()
    try:
        np.testing.assert_array_equal(results.get(timeout=60), parent.numpy())
    finally:
        child.join(30)
        if child.is_alive():
            child.kill()
    assert child.exitcode == 0


@pytest.mark.parametrize("rows", [1, 2, 3, 4, 5, 6, 9])
@pytest.mark.parametrize("outputs", [1, 6, 7, 8])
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
    # erf within 4e-7 puts GELU = x (1 + erf(x / sqrt 2)) / 2 within |x| 2e-7 plus float32
    # rounding: about 1.2e-6 at |x| = 3-6 (the clamp is at 4 sqrt 2), a few ulps of the result;
    # how many depends on torch's own erf, which changes between versions
    np.testing.assert_allclose(ours, F.gelu(x).numpy(), rtol=0, atol=2e-6)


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


def test_fused_step_reads_rewards_on_the_models_scale():
    """With ``reward_scale="symlog"`` the kernel is given sign(r) log(1 + |r|), as the op-by-op
    step and the full pass read them."""
    belief = belief_with(reward_scale="symlog")
    states, rho, resets = frames(3, 20)
    rho = rho * 10 - 3  # of both signs, and past 1, where symlog is not the identity
    fused, _ = stepped(belief, "auto", None, states, rho, resets)
    ops, _ = stepped(belief, "ops", None, states, rho, resets)
    torch.testing.assert_close(fused, ops, rtol=0, atol=1e-5)
    mu, std = belief.infer(states, rho, resets)
    torch.testing.assert_close(fused, torch.cat([mu, std], -1), rtol=0, atol=1e-5)
    belief.config.reward_scale = "linear"  # the same weights, reading r itself
    linear, _ = stepped(belief, "auto", None, states, rho, resets)
    assert (linear - fused).abs().max() > 1e-3
