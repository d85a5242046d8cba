"""Belief models: shapes, alignment/causality, RoPE, ELBO masks, gradients, learning."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import tiny_sizes

from craft_model import arrival_rewards, build_belief
from craft_model.modeling_craft import RotaryEmbedding
from pipelines.rl.belief_updates import set_normalization_from
from pipelines.rl.rollout import Rollout

MODELS = ["craft", "craft-sd", "gru", "varibad"]
S, A = 6, 3


def tiny(name: str, **overrides):
    """Small sizes so that every test runs in well under a second on a CPU."""
    sizes = tiny_sizes(name)
    torch.manual_seed(0)
    return build_belief(name, state_dim=S, action_dim=A, reward_decoder_layers=(16, 16),
                        state_decoder_layers=(16, 16), **{**sizes, **overrides})


def context(B: int = 2, T: int = 24, episode: int = 10, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(B, T, S, generator=g)
    next_rewards = torch.randn(B, T, generator=g)
    actions = torch.randn(B, T, A, generator=g)
    resets = torch.zeros(B, T, dtype=torch.bool)
    resets[:, ::episode] = True
    return states, next_rewards, resets, actions


@pytest.mark.parametrize("name", MODELS)
def test_infer_and_step_shapes(name):
    belief = tiny(name)
    states, next_rewards, resets, actions = context(B=3, T=7)
    rho = arrival_rewards(next_rewards, resets)
    mu, std = belief.infer(states, rho, resets, actions)
    assert mu.shape == std.shape == (3, 7, 5)
    assert (std > 0).all()
    # output 0 of a context is the prior
    assert torch.equal(mu[:, 0], torch.zeros(3, 5)) and torch.equal(std[:, 0], torch.ones(3, 5))
    cache = belief.start(3)
    mu_t, std_t = belief.step(cache, states[:, 0], rho[:, 0], resets[:, 0], actions[:, 0])
    assert mu_t.shape == std_t.shape == (3, 5)
    losses = belief.elbo(dict(states=states, next_rewards=next_rewards, resets=resets,
                              actions=actions))
    expected = {"loss", "reward_mse", "kl"} | ({"state_mse"} if name in ("craft-sd", "varibad")
                                              else set())
    assert set(losses) == expected
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())


def test_arrival_rewards():
    next_rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]])
    resets = torch.tensor([[True, False, False, True, False]])
    assert arrival_rewards(next_rewards, resets).tolist() == [[0.0, 1.0, 2.0, 0.0, 4.0]]


def _outputs(belief, states, rho, resets, actions):
    mu, std = belief.infer(states, rho, resets, actions)
    return torch.cat([mu, std], dim=-1)[0]  # (T, 2L)


@pytest.mark.parametrize("name", MODELS)
def test_output_t_sees_exactly_states_to_t_and_rewards_before_t(name):
    """Every model: s_t first affects output t; a_t first affects t + 1; rho_t and reset_t
    first affect t + 1, or t for VariBAD, whose token at s_t carries r_t (reward_lag 0)."""
    belief = tiny(name)
    lag = belief.reward_lag
    assert lag == (0 if name == "varibad" else 1)
    states, next_rewards, resets, actions = context(B=1, T=16, episode=100)
    rho = arrival_rewards(next_rewards, resets)
    base = _outputs(belief, states, rho, resets, actions)
    for t in (1, 4, 9):
        s2 = states.clone()
        s2[0, t] += 1.0
        r2 = rho.clone()
        r2[0, t] += 1.0
        f2 = resets.clone()
        f2[0, t] = True
        a2 = actions.clone()
        a2[0, t] += 1.0
        for label, first, inputs in (("state", t, (s2, rho, resets, actions)),
                                     ("reward", t + lag, (states, r2, resets, actions)),
                                     ("reset", t + lag, (states, rho, f2, actions)),
                                     ("action", t + 1, (states, rho, resets, a2))):
            out = _outputs(belief, *inputs)
            diff = (out - base).abs().amax(-1)
            assert diff[:first].max() < 1e-6, f"{name}: {label} at {t} leaks into an earlier output"
            if label == "action" and name != "varibad":
                assert diff.max() < 1e-6, f"{name} must ignore actions"
            else:
                assert diff[first] > 1e-5, f"{name}: {label} at {t} does not reach output {first}"


def test_first_token_arrival_reward_and_reset_flags_are_ignored():
    belief = tiny("craft")
    states, next_rewards, resets, _ = context(B=1, T=8)
    rho = arrival_rewards(next_rewards, resets)
    base = _outputs(belief, states, rho, resets, None)
    rho2, resets2 = rho.clone(), resets.clone()
    rho2[0, 0] = 5.0  # t = 0 always counts as a reset: its reward is not information
    resets2[0, 0] = False
    assert torch.allclose(_outputs(belief, states, rho2, resets2, None), base, atol=1e-6)


def test_rope_scores_depend_only_on_relative_position():
    rope = RotaryEmbedding(head_dim=16, max_positions=4096, base=10_000.0)
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 1, 1, 1, 16, generator=g)

    def score(m: int, n: int) -> float:
        qm = rope(q, torch.tensor([[m]]))
        kn = rope(k, torch.tensor([[n]]))
        return float((qm * kn).sum())

    for delta in (0, 1, 7, 300):
        ref = score(delta, 0)
        for offset in (1, 50, 1000, 3000):
            assert abs(score(offset + delta, offset) - ref) < 1e-4
    assert abs(score(7, 0) - score(1, 0)) > 1e-3  # and it does depend on the difference
    # the rotation keeps norms, so RoPE changes only angles between queries and keys
    assert torch.allclose(rope(q, torch.tensor([[1234]])).norm(), q.norm(), atol=1e-5)


def _batch(T: int = 24, episode: int = 10):
    states, next_rewards, resets, actions = context(B=2, T=T, episode=episode)
    target_mask = torch.ones(2, T, dtype=torch.bool)
    target_mask[:, episode - 1::episode] = False  # last frame of every episode
    target_mask[:, -1] = False
    valid = torch.ones(2, T, dtype=torch.bool)
    valid[1, -5:] = False  # row 1 is right-padded
    return dict(states=states, next_rewards=next_rewards, resets=resets, actions=actions,
                target_mask=target_mask, valid=valid)


def _loss(belief, batch) -> dict:
    torch.manual_seed(123)  # the same posterior samples (and decode="all" picks) every call
    return {k: v.item() for k, v in belief.elbo(batch).items()}


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("decode", ["next", "all"])
def test_elbo_ignores_masked_targets_and_padding(name, decode):
    belief = tiny(name, decode=decode, decode_samples=4)
    batch = _batch()
    base = _loss(belief, batch)
    # next.reward of an episode's last frame: no transition, and no input (the next frame is
    # a reset whose arrival reward is 0)
    changed = {k: v.clone() for k, v in batch.items()}
    changed["next_rewards"][:, 9] += 10.0
    changed["next_rewards"][:, 19] -= 10.0
    # next state of that frame is a fresh episode: no state target either
    assert _loss(belief, changed) == pytest.approx(base, abs=1e-6)
    # padding frames change nothing
    padded = {k: v.clone() for k, v in batch.items()}
    padded["states"][1, -5:] = 100.0
    padded["next_rewards"][1, -6:] = 100.0  # frame T-6 is the last real one: its target too
    padded["actions"][1, -6:] = 100.0
    assert _loss(belief, padded) == pytest.approx(base, abs=1e-6)
    # a real target does count
    real = {k: v.clone() for k, v in batch.items()}
    real["next_rewards"][0, 3] += 10.0
    assert abs(_loss(belief, real)["reward_mse"] - base["reward_mse"]) > 1e-3


def test_elbo_target_mask_defaults_to_episode_boundaries():
    belief = tiny("craft-sd")
    batch = _batch()
    implicit = {k: v for k, v in batch.items() if k != "target_mask"}
    assert _loss(belief, implicit) == pytest.approx(_loss(belief, batch), abs=1e-6)


def test_elbo_rejects_bad_batches():
    belief = tiny("craft")
    batch = _batch()
    with pytest.raises(ValueError, match="unknown elbo batch keys"):
        belief.elbo({**batch, "rewards": batch["next_rewards"]})
    bad = dict(batch, valid=torch.tensor([[True] * 23 + [False], [False] + [True] * 23]))
    with pytest.raises(ValueError, match="right padding"):
        belief.elbo(bad)
    with pytest.raises(ValueError, match="needs actions"):
        tiny("varibad").elbo({k: v for k, v in batch.items() if k != "actions"})


@pytest.mark.parametrize("name,decode", [("craft", "next"), ("craft-sd", "all"),
                                         ("gru", "next"), ("varibad", "all")])
def test_gradient_reaches_every_parameter(name, decode):
    belief = tiny(name, decode=decode, decode_samples=4)
    belief.elbo(_batch())["loss"].backward()
    for pname, p in belief.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"{name}: no gradient to {pname}"


@pytest.mark.parametrize("name", MODELS)
def test_loss_falls_when_overfitting_one_batch(name):
    belief = tiny(name)
    states, _, resets, actions = context(B=4, T=20, episode=10)
    # learnable targets (smooth states, reward a function of the state), so that the check
    # fails for real reasons only
    states = states.cumsum(1) * 0.2
    next_rewards = torch.tanh(states[..., 0] - states[..., 1])
    batch = dict(states=states, next_rewards=next_rewards, resets=resets, actions=actions)
    opt = torch.optim.Adam(belief.parameters(), lr=3e-3)
    losses = []
    for _ in range(80):
        loss = belief.elbo(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.5 * first, f"{name}: loss {first:.3f} -> {last:.3f}"


@pytest.mark.parametrize("name", ["craft", "varibad"])
def test_normalisation_is_applied_inside(name):
    """A model with statistics on raw data equals one without on pre-normalised data."""
    states, next_rewards, resets, actions = context(B=2, T=12)
    mean, std = torch.randn(S), torch.rand(S) + 0.5
    rmean, rstd = 0.7, 3.0
    raw = tiny(name)
    raw.set_normalization(mean, std, rmean, rstd)
    plain = tiny(name)
    rho = arrival_rewards(next_rewards, resets)
    a = raw.infer(states, rho, resets, actions)
    b = plain.infer((states - mean) / std, (rho - rmean) / rstd, resets, actions)
    for x, y in zip(a, b, strict=True):
        assert torch.allclose(x, y, atol=1e-5)
    assert not torch.allclose(a[0], plain.infer(states, rho, resets, actions)[0], atol=1e-3)


def test_normalisation_validation():
    belief = tiny("gru")
    belief.set_normalization(state_std=[1.0, 0.0, 2.0, 1.0, 1.0, 1.0])
    assert belief.state_std.tolist() == [1.0, 1.0, 2.0, 1.0, 1.0, 1.0]  # constant dim: centred
    with pytest.raises(ValueError, match="shape"):
        belief.set_normalization(state_mean=[0.0, 1.0])
    with pytest.raises(ValueError, match=">= 0"):
        belief.set_normalization(reward_std=-1.0)
    with pytest.raises(ValueError, match="finite"):
        belief.set_normalization(reward_mean=float("nan"))


def test_craft_config_rejects_unknown_cross_kv():
    with pytest.raises(ValueError, match="cross_kv must be one of split, joint, got 'both'"):
        tiny("craft", cross_kv="both")


@pytest.mark.parametrize("reward_state", [False, True])
def test_craft_reward_stream_reads_the_states_only_with_reward_state(reward_state):
    """The paper's reward stream sees (rho_t, reset_t) alone: other states under the same
    rewards leave u^r unchanged. With `reward_state` each token carries s_t, so they change
    it, position by position (causally: a state changed at t changes u^r from t on)."""
    belief = tiny("craft", reward_state=reward_state).eval()
    assert belief.reward_embed[0].in_features == 2 + S * reward_state
    streams = []
    belief.ln_reward.register_forward_hook(lambda _m, _i, out: streams.append(out))
    states, next_rewards, resets, actions = context(B=1, T=12)
    rho = arrival_rewards(next_rewards, resets)
    moved = states.clone()
    moved[:, 6] += 1.0
    belief.infer(states, rho, resets)
    belief.infer(moved, rho, resets)
    before, after = streams
    assert torch.equal(before[:, :6], after[:, :6])
    assert torch.equal(before, after) != reward_state


@pytest.mark.parametrize("name", MODELS)
def test_context_longer_than_allowed_errors(name):
    belief = tiny(name, max_context_len=8)
    states, next_rewards, resets, actions = context(B=1, T=9)
    rho = arrival_rewards(next_rewards, resets)
    with pytest.raises(ValueError, match="max_context_len=8"):
        belief.infer(states, rho, resets, actions)
    with pytest.raises(ValueError, match="max_context_len=8"):
        belief.elbo(dict(states=states, next_rewards=next_rewards, resets=resets,
                         actions=actions))
    belief.infer(states[:, :8], rho[:, :8], resets[:, :8], actions[:, :8])  # 8 is fine
    cache = belief.start(1)
    for t in range(8):
        belief.step(cache, states[:, t], rho[:, t], resets[:, t], actions[:, t])
    with pytest.raises(ValueError, match="max_context_len=8"):
        belief.step(cache, states[:, 8], rho[:, 8], resets[:, 8], actions[:, 8])
    belief.clear(cache, torch.tensor([True]))  # a new context starts from zero
    belief.step(cache, states[:, 0], rho[:, 0], resets[:, 0], actions[:, 0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name", MODELS)
def test_cuda_infer_matches_step(name, monkeypatch):
    # cuDNN's GRU would otherwise run in TF32, whose rounding is far above float32's
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    belief = tiny(name).cuda()
    states, next_rewards, resets, actions = (x.cuda() for x in context(B=2, T=40))
    rho = arrival_rewards(next_rewards, resets)
    mu, _ = belief.infer(states, rho, resets, actions)
    cache = belief.start(2)
    prev = torch.zeros_like(actions[:, 0])
    for t in range(40):
        mu_t, _ = belief.step(cache, states[:, t], rho[:, t], resets[:, t], prev)
        prev = actions[:, t]
        assert torch.allclose(mu_t, mu[:, t], atol=1e-4)


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", MODELS)
def test_bf16_autocast_infer_matches_step(name, device):
    """Under bf16 autocast (how pretraining runs on a GPU) `step` and `infer` still give the
    same beliefs, to bf16's rounding (8-bit mantissa: a few 2^-7 at values near 1)."""
    belief = tiny(name).to(device).eval()
    states, next_rewards, resets, actions = (x.to(device) for x in context(B=2, T=40))
    rho = arrival_rewards(next_rewards, resets)
    with torch.autocast(device, dtype=torch.bfloat16), torch.no_grad():
        mu, std = belief.infer(states, rho, resets, actions)
        cache = belief.start(2)
        prev = torch.zeros_like(actions[:, 0])
        steps = []
        for t in range(40):
            steps.append(belief.step(cache, states[:, t], rho[:, t], resets[:, t], prev))
            prev = actions[:, t]
    assert mu.dtype == torch.bfloat16  # autocast did run the model in bf16
    mu_s = torch.stack([m for m, _ in steps], 1).float()
    std_s = torch.stack([s for _, s in steps], 1).float()
    assert torch.allclose(mu_s, mu.float(), atol=3e-2, rtol=2e-2)
    assert torch.allclose(std_s, std.float(), atol=3e-2, rtol=2e-2)


@pytest.mark.skipif(not torch.cuda.is_available()
                    or torch.cuda.get_device_capability() < (8, 0),
                    reason="needs a CUDA GPU with flash attention (compute capability 8.0+)")
def test_cuda_training_runs_on_flash_attention():
    """The ELBO's attentions (causal, unmasked) take the fused flash kernel under bf16
    autocast: with every other SDPA backend disabled, forward and backward still run."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    torch.manual_seed(0)
    belief = build_belief("craft", state_dim=S).cuda()  # the paper's sizes: head dim 64
    states, next_rewards, resets, _ = (x.cuda() for x in context(B=4, T=200, episode=50))
    with sdpa_kernel(SDPBackend.FLASH_ATTENTION), torch.autocast("cuda", dtype=torch.bfloat16):
        losses = belief.elbo(dict(states=states, next_rewards=next_rewards, resets=resets))
        losses["loss"].backward()
    assert torch.isfinite(losses["loss"])
    assert all(p.grad is not None for p in belief.parameters() if p.requires_grad)


# ------------------------------------------------------------------ objective options


def test_kl_to_previous_posterior_is_the_kl_between_consecutive_outputs():
    belief = tiny("gru", kl_to="previous").eval()
    states, next_rewards, resets, _ = context(B=2, T=12)
    losses = belief.elbo(dict(states=states, next_rewards=next_rewards, resets=resets))
    mu, std = belief.infer(states, arrival_rewards(next_rewards, resets), resets)  # (B, T, L)
    var = std.pow(2)
    # output t against output t - 1; output 0 is the prior, so output 1 pays KL to N(0, I)
    kl = 0.5 * (var[:, :-1].log() - var[:, 1:].log()
                + (var[:, 1:] + (mu[:, 1:] - mu[:, :-1]).pow(2)) / var[:, :-1] - 1).sum(-1)
    assert losses["kl"].item() == pytest.approx(kl.mean().item(), rel=1e-5)
    prior = tiny("gru").eval().elbo(dict(states=states, next_rewards=next_rewards,
                                         resets=resets))
    kl_prior = 0.5 * (mu[:, 1:].pow(2) + var[:, 1:] - 1 - var[:, 1:].log()).sum(-1)
    assert prior["kl"].item() == pytest.approx(kl_prior.mean().item(), rel=1e-5)
    assert abs(prior["kl"].item() - losses["kl"].item()) > 1e-4


class NextStateReward(torch.nn.Module):
    """Decodes r_{j+1} as s_{j+1}[0], on whatever scale it is given."""

    def forward(self, belief, state, next_state, action):
        return next_state[..., 0]


@pytest.mark.parametrize("targets", ["normalized", "raw"])
def test_reward_targets_raw_or_normalised(targets):
    belief = tiny("gru", reward_targets=targets)
    belief.set_normalization(reward_mean=2.0, reward_std=4.0)
    belief.reward_decoder = NextStateReward()
    states, _, resets, _ = context(B=2, T=12)
    next_rewards = torch.roll(states[..., 0], -1, dims=1)  # r_{t+1} = s_{t+1}[0], raw
    losses = belief.elbo(dict(states=states, next_rewards=next_rewards, resets=resets))
    # the decoder sees normalised states (identity statistics here), so it outputs raw rewards
    assert (losses["reward_mse"].item() < 1e-10) == (targets == "raw")
    r = torch.tensor([6.0])
    assert belief.reward_target(r).item() == (6.0 if targets == "raw" else 1.0)
    assert belief.reward_from_target(belief.reward_target(r)).item() == 6.0


@pytest.mark.parametrize("name", MODELS)
def test_symlog_rewards_are_read_and_decoded_on_their_scale(name):
    """A model with ``reward_scale="symlog"`` equals the same weights on the linear scale given
    sign(r) log(1 + |r|); its decoder's targets are those, normalised, and invert to r."""
    states, next_rewards, resets, actions = context(B=2, T=12)
    next_rewards = next_rewards * 5  # past |r| = 1, where symlog is not near the identity
    symlog = tiny(name, reward_scale="symlog")
    linear = tiny(name)
    for belief in (symlog, linear):
        belief.set_normalization(reward_mean=0.3, reward_std=1.5)
    rho = arrival_rewards(next_rewards, resets)
    squashed = torch.sign(rho) * torch.log1p(rho.abs())
    for x, y in zip(symlog.infer(states, rho, resets, actions),
                    linear.infer(states, squashed, resets, actions), strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-5)
    caches = symlog.start(2), linear.start(2)
    for t in range(3):  # the rollouts' step too
        for x, y in zip(symlog.step(caches[0], states[:, t], rho[:, t], resets[:, t],
                                    actions[:, t]),
                        linear.step(caches[1], states[:, t], squashed[:, t], resets[:, t],
                                    actions[:, t]), strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=1e-5)
    r = torch.tensor([-20.0, 0.0, 9.0])
    torch.testing.assert_close(symlog.reward_target(r),
                               (torch.sign(r) * torch.log1p(r.abs()) - 0.3) / 1.5)
    torch.testing.assert_close(symlog.reward_from_target(symlog.reward_target(r)), r)
    assert not torch.allclose(symlog.reward_target(r), linear.reward_target(r))
    with pytest.raises(ValueError, match="reward_scale must be one of"):
        tiny(name, reward_scale="log")


def test_a_scratch_beliefs_first_statistics_are_those_of_its_scale():
    """`craft finetune`'s belief from scratch normalises with its first meta-episodes'
    statistics: of sign(r) log(1 + |r|) on the symlog scale, of r on the linear one."""
    T, N, state_dim = 6, 2, 39
    rewards = np.linspace(0.0, 9.0, T * N).reshape(T, N)
    rollout = Rollout(states=np.random.default_rng(0).normal(size=(T, N, state_dim)),
                      goals=np.zeros((T, N, 3)), rewards=rewards,
                      success=np.zeros((T, N), bool), episode_end=np.zeros((T, N), bool),
                      tasks=["reach-v3"] * N, variations=np.arange(N))
    for scale, seen in (("symlog", np.log1p(rewards)), ("linear", rewards)):
        belief = build_belief("gru", state_dim=state_dim, reward_scale=scale, **tiny_sizes("gru"))
        set_normalization_from(belief, rollout)
        assert belief.reward_mean.item() == pytest.approx(seen.mean(), rel=1e-6)
        assert belief.reward_std.item() == pytest.approx(seen.std(), rel=1e-6)


def test_reward_decoder_reads_the_next_state_only_when_asked():
    states, _, _, _ = context(B=1, T=3)
    b = torch.zeros(1, 5)
    for flag in (False, True):
        decoder = tiny("craft", reward_decoder_next_state=flag).reward_decoder
        out = decoder(b, states[:, 0], states[:, 1], None)
        other = decoder(b, states[:, 0], states[:, 2], None)
        assert (out != other).any() == flag
