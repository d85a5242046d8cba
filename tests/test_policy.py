"""The PPO agent's networks: shapes, normalisation and gradient isolation from the belief."""

from __future__ import annotations

import pytest
import torch
from conftest import tiny_sizes

from craft_model import build_belief
from craft_model.configuration_policy import PolicyConfig
from craft_model.modeling_policy import ActorCritic, RunningNorm


def test_running_norm_matches_the_batch_statistics():
    torch.manual_seed(0)
    data = torch.randn(1000, 3) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([2.0, -1.0, 0])
    norm = RunningNorm(3)
    for chunk in data.split(137):
        norm.update(chunk)
    assert torch.allclose(norm.mean.float(), data.mean(0), atol=1e-5)
    assert torch.allclose(norm.var.float(), data.var(0, unbiased=False), rtol=1e-4)
    assert norm(data).mean(0).abs().max() < 1e-4


def test_actor_critic_shapes_and_log_probs():
    policy = ActorCritic(PolicyConfig(state_dim=39, action_dim=4, belief_dim=5))
    state, belief = torch.randn(7, 39), torch.randn(7, 10)
    action, logp, value = policy.rollout_policy().act(state, belief)
    assert action.shape == (7, 4) and logp.shape == (7,) and value.shape == (7,)
    new_logp, entropy, new_value = policy.evaluate(state, belief, action)
    torch.testing.assert_close(new_logp, logp)
    torch.testing.assert_close(new_value, value)
    assert entropy.shape == (7,)
    with pytest.raises(ValueError, match="with a belief input"):
        policy.rollout_policy().act(state, None)
    plain = ActorCritic(PolicyConfig(state_dim=39, action_dim=4))
    assert plain.rollout_policy().act(state, None)[0].shape == (7, 4)


@pytest.mark.parametrize("belief_dim, preset", [(0, {}), (5, {}), (
    5, {"normalize_belief": True, "std_range": (0.5, 1.5), "init_log_std": -1.0}), (
    3, {"belief_input": "goal", "normalize_belief": True})])
def test_rollout_policy_gives_the_agents_numbers(belief_dim, preset):
    """The fused pass (actor and critic side by side) equals the two networks, normalised
    states (and beliefs) and a clamped std included, and it is a snapshot: a later update does
    not reach it."""
    torch.manual_seed(0)
    agent = ActorCritic(PolicyConfig(state_dim=39, action_dim=4, belief_dim=belief_dim,
                                     hidden_layers=(32, 16), **preset))
    width = agent.config.input_dim
    agent.update_input_norms(torch.randn(500, 39) * 3 + 1,
                             torch.randn(500, width) * 2 - 1 if width else None)
    with torch.no_grad():  # non-trivial output layers (they start near zero)
        for p in agent.parameters():
            p.add_(0.1 * torch.randn_like(p))
    state = torch.randn(6, 39) * 3
    belief = torch.randn(6, width) if belief_dim else None
    policy = agent.rollout_policy()
    if "std_range" in preset:  # exp(-1) = 0.37, clamped up to 0.5
        assert torch.all(policy.std == 0.5)
        assert torch.all(agent.distribution(state[:1], belief[:1]).stddev == 0.5)
    mean, _, value = policy.act(state, belief, deterministic=True)
    dist = agent.distribution(state, belief)
    torch.testing.assert_close(mean, dist.mean.detach(), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(value, agent.value(state, belief).detach(), atol=1e-6,
                               rtol=1e-5)
    action, logp, _ = policy.act(state, belief)
    torch.testing.assert_close(logp, dist.log_prob(action).sum(-1).detach(), atol=1e-5,
                               rtol=1e-5)
    with torch.no_grad():
        agent.critic.net[-1].bias.add_(1.0)
    torch.testing.assert_close(policy.act(state, belief)[2], value)  # the snapshot
    torch.testing.assert_close(agent.rollout_policy().act(state, belief)[2], value + 1.0)


def test_sampled_actions_follow_the_policy_gaussian():
    torch.manual_seed(0)
    policy = ActorCritic(PolicyConfig(state_dim=39, action_dim=4, init_log_std=-0.5))
    state = torch.randn(1, 39).expand(20_000, 39)
    action, logp, _ = policy.rollout_policy().act(state, None)
    dist = policy.distribution(state[:1], None)
    torch.testing.assert_close(action.mean(0), dist.mean[0], atol=0.02, rtol=0)
    torch.testing.assert_close(action.std(0), dist.stddev[0], atol=0.01, rtol=0)
    torch.testing.assert_close(logp, dist.log_prob(action).sum(-1), atol=1e-5, rtol=1e-5)
    mean_action = policy.rollout_policy().act(state[:3], None, deterministic=True)[0]
    torch.testing.assert_close(mean_action, dist.mean.detach().expand(3, 4))


def test_no_policy_gradient_reaches_the_belief():
    torch.manual_seed(0)
    belief_model = build_belief("craft", state_dim=6, **tiny_sizes("craft"))
    policy = ActorCritic(PolicyConfig(state_dim=6, action_dim=2, belief_dim=5))
    states = torch.randn(1, 8, 6)
    resets = torch.zeros(1, 8, dtype=torch.bool)
    mu, std = belief_model.infer(states, torch.randn(1, 8), resets)  # with autograd
    logp, entropy, value = policy.evaluate(states[0], torch.cat([mu, std], -1)[0],
                                           torch.randn(8, 2))
    (logp.sum() + value.sum() + entropy.sum()).backward()
    assert all(p.grad is None for p in belief_model.parameters())
    assert policy.log_std.grad is not None


@pytest.mark.parametrize("fields, message", [
    ({"belief_dim": 5, "belief_smoothing": 1.0}, r"in \[0, 1\)"),
    ({"belief_dim": 5, "belief_smoothing": -0.1}, r"in \[0, 1\)"),
    ({"belief_dim": 0, "belief_smoothing": 0.5}, "needs a belief input"),
    ({"belief_dim": 3, "belief_input": "goal", "belief_smoothing": 0.5}, "an oracle's goal")])
def test_belief_smoothing_is_refused_where_it_means_nothing(fields, message):
    with pytest.raises(ValueError, match=message):
        PolicyConfig(state_dim=39, action_dim=4, **fields)
    assert PolicyConfig(state_dim=39, action_dim=4, belief_dim=5,
                        belief_smoothing=0.9).belief_smoothing == 0.9
