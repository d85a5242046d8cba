"""Incremental inference: a run of `step` calls gives the numbers of one `infer` pass."""

from __future__ import annotations

import pytest
import torch
from conftest import tiny_sizes

from craft_model import arrival_rewards, build_belief

MODELS = ["craft", "craft-sd", "gru", "varibad"]
S, A = 5, 2


def tiny(name: str, **overrides):
    sizes = {**tiny_sizes(name), **overrides}
    torch.manual_seed(0)
    belief = build_belief(name, state_dim=S, action_dim=A, reward_decoder_layers=(8,),
                          state_decoder_layers=(8,), **sizes)
    belief.set_normalization(torch.linspace(-1, 1, S), torch.linspace(0.5, 2, S), 0.2, 1.5)
    return belief.eval()


def meta_episode(B: int, T: int, seed: int):
    """Episodes of uneven lengths per row, so resets fall at different steps in each row."""
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(B, T, S, generator=g).cumsum(1) * 0.1
    next_rewards = torch.rand(B, T, generator=g)
    actions = torch.rand(B, T, A, generator=g) * 2 - 1
    resets = torch.rand(B, T, generator=g) < 1 / 150
    resets[:, 0] = True
    return states, arrival_rewards(next_rewards, resets), resets, actions


def run_steps(belief, cache, states, rho, resets, actions, clear_at=None):
    """Step through (B, T) frames; `clear_at[b]` starts a new context in row b at that step."""
    B, T, _ = states.shape
    mus, stds = [], []
    prev_action = torch.zeros(B, A)
    for t in range(T):
        if clear_at is not None:
            mask = torch.tensor([c == t for c in clear_at])
            belief.clear(cache, mask)
            prev_action[mask] = 0.0
        mu, std = belief.step(cache, states[:, t], rho[:, t], resets[:, t], prev_action)
        prev_action = actions[:, t]
        mus.append(mu)
        stds.append(std)
    return torch.stack(mus, 1), torch.stack(stds, 1)


@pytest.mark.parametrize("name", MODELS)
def test_step_equals_infer_over_1000_tokens_with_resets(name):
    belief = tiny(name)
    states, rho, resets, actions = meta_episode(B=3, T=1000, seed=0)
    assert resets[:, 1:].sum() >= 9  # several episodes per row
    mu, std = belief.infer(states, rho, resets, actions)
    mu_s, std_s = run_steps(belief, belief.start(3), states, rho, resets, actions)
    assert (mu_s - mu).abs().max() < 1e-5
    assert (std_s - std).abs().max() < 1e-5


@pytest.mark.parametrize("name", MODELS)
def test_per_row_clear_matches_infer_on_split_contexts(name):
    belief = tiny(name)
    T = 600
    states, rho, resets, actions = meta_episode(B=2, T=T, seed=1)
    clear_at = [250, 430]  # each row starts a second context at its own step
    mu_s, std_s = run_steps(belief, belief.start(2), states, rho, resets, actions, clear_at)
    for row, cut in enumerate(clear_at):
        for lo, hi in ((0, cut), (cut, T)):
            part = slice(lo, hi)
            r = slice(row, row + 1)
            mu, std = belief.infer(states[r, part], rho[r, part], resets[r, part],
                                   actions[r, part])
            assert (mu_s[r, part] - mu).abs().max() < 1e-5, (row, lo)
            assert (std_s[r, part] - std).abs().max() < 1e-5, (row, lo)
    # the first frame of the new context gets the prior
    assert torch.equal(mu_s[0, 250], torch.zeros(5))


@pytest.mark.parametrize("name", ["craft", "gru"])
def test_bfloat16_cache_stays_within_bf16_tolerance_of_infer(name):
    """A bf16 key/value cache (the rollouts' default) changes CRAFT's beliefs by bf16 rounding
    only; a recurrent model has no keys or values and ignores it."""
    belief = tiny(name)
    states, rho, resets, actions = meta_episode(B=3, T=400, seed=2)
    mu, std = belief.infer(states, rho, resets, actions)
    cache = belief.start(3, kv_dtype=torch.bfloat16)
    mu_s, std_s = run_steps(belief, cache, states, rho, resets, actions)
    assert mu_s.dtype == torch.float32
    error = max((mu_s - mu).abs().max().item(), (std_s - std).abs().max().item())
    if name == "craft":
        assert all(b.dtype == torch.bfloat16 for b in cache.buffers)
        assert 0 < error < 2e-2  # rounded, but only by bf16's 8-bit mantissa
    else:
        assert error < 1e-5


def test_step_rejects_wrong_shapes():
    belief = tiny("craft")
    cache = belief.start(2)
    with pytest.raises(ValueError, match="state must be"):
        belief.step(cache, torch.zeros(3, S), torch.zeros(3), torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="needs actions"):
        tiny("varibad").step(tiny("varibad").start(2), torch.zeros(2, S), torch.zeros(2),
                             torch.zeros(2, dtype=torch.bool))


@pytest.mark.parametrize("cross_kv, cross_rope, reward_state, reward_embed_dim", [
    ("split", True, False, 4), ("joint", True, False, 4), ("split", False, False, 4),
    ("joint", False, False, 4), ("split", True, True, 4), ("joint", False, True, 4),
    ("joint", True, True, 12)])
def test_craft_step_equals_infer_with_two_blocks_per_stack(cross_kv, cross_rope, reward_state,
                                                           reward_embed_dim):
    """Deeper stacks: every self-attention block caches its own keys and values, and cross
    blocks after the first query with their input instead of the state stream; with both
    kinds of cross-attention memory (the paper's split keys and values, or joint), with and
    without RoPE in the cross-attention, with the paper's reward tokens and with tokens that
    carry their state, also embedded wider than the states (the goal recipe's)."""
    torch.manual_seed(0)
    sizes = {**tiny_sizes("craft"), "reward_embed_dim": reward_embed_dim}
    belief = build_belief("craft", state_dim=S, action_dim=A, reward_decoder_layers=(8,),
                          n_blocks=2, cross_kv=cross_kv, cross_rope=cross_rope,
                          reward_state=reward_state, **sizes).eval()
    assert belief.cross_blocks[0].attn.key.in_features == (32 if cross_kv == "joint" else 16)
    states, rho, resets, actions = meta_episode(B=2, T=300, seed=3)
    clear_at = [120, 301]  # row 0 starts a second context: the rows' positions differ
    mu_s, std_s = run_steps(belief, belief.start(2), states, rho, resets, actions, clear_at)
    for row, cut in enumerate(clear_at):
        for lo, hi in ((0, min(cut, 300)), (cut, 300)):
            if lo >= hi:
                continue
            r, part = slice(row, row + 1), slice(lo, hi)
            mu, std = belief.infer(states[r, part], rho[r, part], resets[r, part])
            assert (mu_s[r, part] - mu).abs().max() < 1e-5, (row, lo)
            assert (std_s[r, part] - std).abs().max() < 1e-5, (row, lo)


def test_craft_step_follows_weights_changed_in_place():
    """The step works on its own packing of the weights; an in-place update (an optimiser
    step) between steps must reach it, even for a cache started before the update."""
    belief = tiny("craft")
    states, rho, resets, actions = meta_episode(B=2, T=50, seed=4)
    cache = belief.start(2)
    run_steps(belief, belief.start(2), states, rho, resets, actions)  # packs the old weights
    with torch.no_grad():
        for p in belief.parameters():
            p.add_(0.05 * torch.randn_like(p))
    mu, std = belief.infer(states, rho, resets)
    mu_s, std_s = run_steps(belief, cache, states, rho, resets, actions)
    assert (mu_s - mu).abs().max() < 1e-5
    assert (std_s - std).abs().max() < 1e-5


def test_craft_step_writes_its_cache_in_place():
    """Once reserved, the buffers are never reallocated or copied: every step writes one slot
    per row into the same storage."""
    belief = tiny("craft")
    states, rho, resets, actions = meta_episode(B=2, T=300, seed=5)
    cache = belief.start(2, kv_dtype=torch.bfloat16)
    belief.reserve(cache, 300)  # more than the first capacity of 256
    assert cache.capacity == 300
    storages = [buf.data_ptr() for buf in cache.buffers]
    run_steps(belief, cache, states, rho, resets, actions)
    assert [buf.data_ptr() for buf in cache.buffers] == storages
    # and without a reservation the capacity doubles when full, keeping what was cached
    grown = belief.start(2)
    mu_s, _ = run_steps(belief, grown, states, rho, resets, actions)
    assert grown.capacity == 512
    assert (mu_s - belief.infer(states, rho, resets)[0]).abs().max() < 1e-5


@pytest.mark.parametrize("cross_kv, cross_rope, reward_state", [("split", True, False),
                                                                ("joint", False, True)])
def test_craft_bucketed_step_equals_infer(monkeypatch, cross_kv, cross_rope, reward_state):
    """The code a GPU captures as CUDA graphs (positions read on the device, writes by index,
    attention over a whole bucket of slots under masks), run uncaptured on the CPU."""
    from craft_model import modeling_craft

    monkeypatch.setattr(modeling_craft, "GRAPH_BUCKET", 64)  # 300 steps cross 5 buckets
    belief = tiny("craft", cross_kv=cross_kv, cross_rope=cross_rope, reward_state=reward_state)
    belief.step_graphs = "buckets"
    calls = []
    bucketed = belief._bucketed_step
    monkeypatch.setattr(belief, "_bucketed_step",
                        lambda *a: calls.append(a[2]) or bucketed(*a))
    states, rho, resets, actions = meta_episode(B=3, T=300, seed=6)
    mu, std = belief.infer(states, rho, resets)
    for kv_dtype, tol in ((None, 1e-5), (torch.bfloat16, 2e-2)):
        calls.clear()
        mu_s, std_s = run_steps(belief, belief.start(3, kv_dtype), states, rho, resets, actions)
        assert len(calls) == 300  # every step took the bucketed path
        assert (mu_s - mu).abs().max() < tol
        assert (std_s - std).abs().max() < tol


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_craft_cuda_graph_step_equals_infer():
    belief = tiny("craft").cuda()
    states, rho, resets, actions = (t.cuda() for t in meta_episode(B=3, T=600, seed=7))
    mu, std = belief.infer(states, rho, resets)
    cache = belief.start(3)
    belief.reserve(cache, 600)
    mu_s, std_s = run_steps(belief, cache, states, rho, resets, actions)
    assert len(cache.graphs) == 2  # positions 0-511 and 512-599: one graph per bucket
    assert (mu_s - mu).abs().max() < 1e-4
    assert (std_s - std).abs().max() < 1e-4


@pytest.mark.parametrize("name", MODELS)
def test_time_step_times_a_step_at_the_position_and_checks_it(name):
    belief = tiny(name)
    assert 0 < belief.time_step(3, 50, torch.bfloat16, repeats=2) < 5
    # timing leaves the model as it was: a real context still steps to infer's numbers
    states, rho, resets, actions = meta_episode(2, 20, seed=3)
    mu, std = belief.infer(states, rho, resets, actions if belief.uses_actions else None)
    mu_s, std_s = run_steps(belief, belief.start(2), states, rho, resets, actions)
    torch.testing.assert_close(mu_s, mu, atol=1e-5, rtol=0)
    limit = belief.config.max_context_len
    with pytest.raises(ValueError, match="max_context_len"):
        belief.time_step(1, limit)
    with pytest.raises(ValueError, match="repeats"):
        belief.time_step(1, 5, repeats=0)
    assert belief.caches_keys_values == name.startswith("craft")
