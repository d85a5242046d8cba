"""Linear probes of belief latents: the fold split, the probes themselves, and end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from craft_data.contexts import ContextData
from craft_model import BeliefModel, arrival_rewards, build_belief, save_belief
from craft_model.configuration_belief import BeliefConfig
from pipelines.probe import (
    format_probe,
    ideal_reward_figures,
    probe_beliefs,
    probe_run,
    read_beliefs,
)
from pipelines.probe_fit import cross_val_accuracy, cross_val_r2, grouped_folds, r2_score

S, A = 6, 2
SMALL_MODELS = {
    "gru": dict(hidden_size=16, state_embed_dim=8, reward_embed_dim=8),
    "craft": dict(d_model=16, n_heads=2, ffn_dim=32, state_embed_dim=8, reward_embed_dim=8),
    "varibad": dict(hidden_size=16, state_embed_dim=8, reward_embed_dim=8, action_embed_dim=4),
}
SMALL_DECODERS = dict(reward_decoder_layers=(16,), state_decoder_layers=(16,))


def tiny_belief(model: str = "gru", state_dim: int = S, action_dim: int = A):
    torch.manual_seed(0)
    return build_belief(model, state_dim=state_dim, action_dim=action_dim, **SMALL_MODELS[model],
                        **SMALL_DECODERS)


def synthetic(tasks: int = 2, variations: int = 4, per_variation: int = 2,
              lengths: tuple[int, ...] = (30,), episode_len: int = 15, goals: bool = True,
              seed: int = 0) -> ContextData:
    """Contexts whose rewards reveal the task (reward level = task index) and, a little, the
    goal's x; states are noise that shows neither. Goal z is constant (as for push-v3)."""
    rng = np.random.default_rng(seed)
    states, rewards, resets, lasts, goal_rows = [], [], [], [], []
    starts, ctx_lengths, ctx_tasks, ctx_groups = [], [], [], []
    frame, context = 0, 0
    for k in range(tasks):
        for v in range(variations):
            goal = np.r_[rng.uniform(-1, 1, 2), 0.5]
            for _ in range(per_variation):
                n = lengths[context % len(lengths)]
                t = np.arange(n)
                states.append(rng.normal(0, 0.1, (n, S)))
                rewards.append(k + 0.3 * goal[0] + rng.normal(0, 0.05, n))
                resets.append(t % episode_len == 0)
                lasts.append((t % episode_len == episode_len - 1) | (t == n - 1))
                goal_rows.append(np.tile(goal, (n, 1)))
                starts.append(frame)
                ctx_lengths.append(n)
                ctx_tasks.append(f"task-{k}")
                ctx_groups.append(k * variations + v)
                frame += n
                context += 1
    return ContextData(
        states=np.concatenate(states).astype(np.float32),
        next_rewards=np.concatenate(rewards).astype(np.float32),
        resets=np.concatenate(resets), episode_last=np.concatenate(lasts),
        context_starts=np.array(starts, np.int64), context_lengths=np.array(ctx_lengths),
        context_tasks=ctx_tasks, context_groups=np.array(ctx_groups, np.int64),
        actions=rng.uniform(-1, 1, (frame, A)).astype(np.float32),
        goals=np.concatenate(goal_rows).astype(np.float32) if goals else None,
    )


# ------------------------------------------------------------------ folds


def test_folds_hold_out_whole_variations_deterministically():
    rng = np.random.default_rng(1)
    groups = rng.integers(0, 23, 200)  # several contexts per variation
    labels = groups % 3  # a variation belongs to one task
    fold = grouped_folds(groups, labels, folds=5, seed=0)
    for g in np.unique(groups):
        assert len(np.unique(fold[groups == g])) == 1, "a variation was split across folds"
    assert set(fold) == set(range(5))
    np.testing.assert_array_equal(fold, grouped_folds(groups, labels, 5, seed=0))
    assert not np.array_equal(fold, grouped_folds(groups, labels, 5, seed=1))
    for k in range(3):  # each task has >= 5 variations: it is in every fold
        assert set(fold[labels == k]) == set(range(5))
    # fewer variations than folds: one fold per variation
    assert sorted(set(grouped_folds(np.array([4, 4, 9]), np.zeros(3, int), 5, 0))) == [0, 1]
    with pytest.raises(ValueError, match="at least 2"):
        grouped_folds(np.array([3, 3, 3]), np.zeros(3, int), 5, 0)


# ------------------------------------------------------------------ probes


def blobs(n_groups: int = 30, per_group: int = 2, dim: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(n_groups), per_group)
    labels = groups % 3
    fold = grouped_folds(groups, labels, 5, seed)
    return rng, groups, labels, fold, dim


def test_classifier_separates_classes_and_not_noise():
    rng, groups, labels, fold, dim = blobs()
    centres = rng.normal(0, 5, (3, dim))
    x = centres[labels] + rng.normal(0, 0.5, (len(labels), dim))
    assert cross_val_accuracy(x, labels, fold, 3) >= 0.98
    noise = rng.normal(0, 1, (len(labels), dim))
    assert cross_val_accuracy(noise, labels, fold, 3) < 0.6  # chance is 1/3


def test_ridge_r2_linear_noise_and_constant_dims():
    rng, groups, labels, fold, dim = blobs(n_groups=100)
    x = rng.normal(0, 1, (len(groups), dim))
    y = x @ rng.normal(0, 1, (dim, 2)) + rng.normal(0, 0.01, (len(groups), 2))
    assert cross_val_r2(x, y, fold) > 0.99
    assert abs(cross_val_r2(rng.normal(0, 1, (len(groups), dim)), y, fold)) < 0.15
    with_constant = np.c_[y, np.full(len(y), 0.7)]  # a constant goal dim: left out, no NaN
    assert cross_val_r2(x, with_constant, fold) == pytest.approx(cross_val_r2(x, y, fold))
    assert r2_score(np.ones((5, 3)), np.zeros((5, 3))) is None
    # two variations, one goal each: every fit side holds one goal, nothing to score
    two = np.repeat([0, 1], 5)
    assert cross_val_r2(x[:10], np.repeat([[0.1, 0.2], [0.4, 0.3]], 5, axis=0), two) is None
    assert r2_score(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 2.0])) == 1.0


# ------------------------------------------------------------------ probe_beliefs


@pytest.mark.parametrize("model", ["craft", "varibad"])
def test_read_beliefs_matches_one_context_at_a_time(model):
    """Batching, right-padding and cutting contexts after the last position change nothing."""
    data = synthetic(lengths=(30, 12, 21))
    belief = tiny_belief(model).eval()
    positions = [1, 5, 11, 20]
    readout = read_beliefs(belief, data, positions, batch_frames=40)  # several batches
    for c in range(data.num_contexts):
        frames = slice(data.context_starts[c], data.context_starts[c] + data.context_lengths[c])
        resets = torch.as_tensor(data.resets[frames])[None]
        with torch.no_grad():
            mu, _ = belief.infer(torch.as_tensor(data.states[frames])[None],
                                 arrival_rewards(torch.as_tensor(data.next_rewards[frames])[None],
                                                 resets), resets,
                                 torch.as_tensor(data.actions[frames])[None])
        for i, p in enumerate(positions):
            if p >= data.context_lengths[c]:
                assert np.isnan(readout.mu[c, i]).all() and np.isnan(readout.running[c, i]).all()
                continue
            np.testing.assert_allclose(readout.mu[c, i], mu[0, p], atol=1e-5)
            np.testing.assert_allclose(readout.running[c, i], mu[0, 1:p + 1].mean(0), atol=1e-5)


class NextStateDecoder(torch.nn.Module):
    """Predicts r_{j+1} as s_{j+1}[0]: exact when rewards are made so, wrong if misaligned."""

    def forward(self, belief, state, next_state, action):
        return next_state[..., 0]


def test_reward_r2_decodes_transition_into_position():
    data = synthetic(lengths=(30,), episode_len=10)
    # r_{t+1} = s_{t+1}[0] inside episodes; a wild value where the pair crosses an episode end
    data.next_rewards[:-1] = data.states[1:, 0]
    data.next_rewards[data.episode_last] = 100.0
    belief = tiny_belief("gru")  # identity normalisation: the decoder sees raw states
    belief.reward_decoder = NextStateDecoder()
    result = probe_beliefs(belief, data, positions=(1, 5, 10, 20, 29))
    assert result["reward_r2"][1] == pytest.approx(1.0) and result["reward_r2"][5] == 1.0
    assert result["reward_r2"][10] is None  # frame 9 ends an episode: no transition
    assert result["reward_r2"][29] == pytest.approx(1.0)


class NearlyConstantDecoder(torch.nn.Module):
    """Decodes r_p = 5 + 1e-3 s_p[0] on a normalised scale (mean 2, std 4), 0.01 too high."""

    def forward(self, belief, state, next_state, action):
        return (5.0 + 1e-3 * next_state[..., 0] + 0.01 - 2.0) / 4.0


def test_reward_errors_are_in_reward_units_and_tell_a_nearly_constant_target():
    """Every context earns about 5, varying by 1e-4: the decoder, off by 0.01 everywhere, has
    an R^2 in the thousands below 0 and an error of exactly 0.01 in reward units; the copy's
    error is the one-step change of the reward."""
    data = synthetic(lengths=(30,), episode_len=30)
    data.next_rewards[:-1] = 5.0 + 1e-3 * data.states[1:, 0]  # r_p = 5 + 1e-3 s_p[0]
    belief = tiny_belief("gru")  # identity state normalisation: the decoder sees raw states
    belief.reward_mean.fill_(2.0)
    belief.reward_std.fill_(4.0)
    belief.reward_decoder = NearlyConstantDecoder()
    p = 5
    result = probe_beliefs(belief, data, positions=(p,))
    starts = data.context_starts
    target, copy = data.next_rewards[starts + p - 1], data.next_rewards[starts + p - 2]
    assert result["reward_rmse"][p] == pytest.approx(0.01, rel=1e-4)
    assert result["reward_r2"][p] < -1000
    assert result["reward_rmse_copy"][p] == pytest.approx(np.sqrt(np.mean((target - copy) ** 2)),
                                                          rel=1e-4)
    assert result["reward_rmse_copy"][p] < 1e-3
    assert result["per_task"]["task-0"]["reward_rmse"][p] == pytest.approx(0.01, rel=1e-4)
    table = format_probe(result)
    assert "reward_rmse_copy" in table and "task-1: reward_rmse" in table


def test_probe_beliefs_keys_positions_and_determinism():
    data = synthetic(variations=10, lengths=(30, 12))  # alternate contexts are short
    belief = tiny_belief("gru")
    result = probe_beliefs(belief, data, positions=(1, 10, 20, 100, 1000), seed=0)
    assert result["positions"] == [1, 10, 20]  # 100 and 1000: beyond every context
    for metric in ("accuracy", "accuracy_mean", "goal_r2", "goal_r2_mean", "reward_r2"):
        assert list(result[metric]) == [1, 10, 20]
        assert all(v is None or np.isfinite(v) for v in result[metric].values())
    assert result["contexts"] == {1: 40, 10: 40, 20: 20}
    assert result["variations"] == {1: 20, 10: 20, 20: 20}
    assert result["tasks"] == ["task-0", "task-1"] and result["chance"] == 0.5
    assert result["folds"] == 5 and result["model_type"] == "gru"
    assert 0.0 <= result["accuracy"][1] <= 1.0
    # output 1 has seen no reward yet (rho_0 is a reset), output 10 has seen nine
    assert result["accuracy"][10] >= 0.9 and result["accuracy_mean"][10] >= 0.9
    assert result["accuracy_mean"][1] == result["accuracy"][1]  # a mean of one output
    assert belief.training  # build_belief's mode is restored
    again = probe_beliefs(belief, data, positions=(1, 10, 20, 100, 1000), seed=0)
    assert json.dumps(again) == json.dumps(result)
    table = format_probe(result)
    assert "p=20" in table and "accuracy_mean" in table and "chance" in table


@pytest.mark.parametrize("model", ["craft", "varibad"])
def test_probe_beliefs_other_models(model):
    result = probe_beliefs(tiny_belief(model), synthetic(), positions=(1, 10), folds=3)
    assert result["folds"] == 3 and result["model_type"] == model
    assert all(np.isfinite(result[m][10]) for m in ("accuracy", "goal_r2", "reward_r2"))


def test_probe_without_goals_and_errors():
    belief = tiny_belief("gru")
    result = probe_beliefs(belief, synthetic(goals=False), positions=(1, 10))
    assert result["goal_r2"] is None and result["goal_r2_mean"] is None
    assert result["accuracy"][10] is not None
    assert "goal_r2" in format_probe(result)
    with pytest.raises(ValueError, match="at least 2"):
        probe_beliefs(belief, synthetic(tasks=1, variations=1), positions=(1,))
    with pytest.raises(ValueError, match="beyond every context"):
        probe_beliefs(belief, synthetic(), positions=(30, 500))
    with pytest.raises(ValueError, match=">= 1"):
        probe_beliefs(belief, synthetic(), positions=(0, 10))
    with pytest.raises(ValueError, match="dimensions"):
        probe_beliefs(tiny_belief("gru", state_dim=S + 1), synthetic(), positions=(1,))
    data = synthetic()
    data.actions = None
    with pytest.raises(ValueError, match="with_actions"):
        probe_beliefs(tiny_belief("varibad"), data, positions=(1,))


# ------------------------------------------------------------------ probe_run


@pytest.mark.parametrize("model", ["gru", "varibad"])
def test_probe_run_end_to_end(reach4, tmp_path, model):
    run = tmp_path / "run"
    save_belief(tiny_belief(model, state_dim=39, action_dim=4), run / "checkpoints" / "last")
    result = probe_run(run, reach4, positions=(1, 10, 100), seed=0)
    assert result["positions"] == [1, 10]  # contexts are 2 x 30 frames
    assert result["tasks"] == ["reach-v3"] and result["chance"] == 1.0
    assert result["contexts"] == {1: 4, 10: 4} and result["variations"] == {1: 4, 10: 4}
    assert result["folds"] == 4 and result["accuracy"][10] == 1.0  # one task
    assert all(np.isfinite(result[m][10]) for m in ("goal_r2", "goal_r2_mean", "reward_r2"))
    assert result["run"] == str(run) and result["dataset"] == str(reach4)
    json.dumps(result)
    table = format_probe(result)
    assert table.splitlines()[1].split() == ["metric", "p=1", "p=10"]


# ------------------------------------------------------------------ figures that cannot flatter


class RewardMeanBelief(BeliefModel):
    """A belief with a known answer: latent 0 is the mean of the arrival rewards seen so far
    (std 0.1), the other latents are the prior. It reads no state at all."""

    @property
    def model_type(self) -> str:
        return "reward-mean"

    def _encode(self, states, reward_tokens, prev_actions):
        rho, reset = reward_tokens[..., 0], reward_tokens[..., 1]
        seen = 1.0 - reset
        mean = ((rho * seen).cumsum(1) / seen.cumsum(1).clamp(min=1.0))[:, :-1]  # outputs 1..
        L = self.config.latent_dim
        mu = torch.zeros(*mean.shape, L)
        mu[..., 0] = mean
        logvar = torch.zeros_like(mu)
        logvar[..., 0] = 2 * np.log(0.1)
        return torch.cat([mu, logvar], dim=-1)


def test_figures_on_contexts_whose_rewards_hold_the_goal_and_states_do_not():
    """Rewards are the goal's x, constant along each context; states are noise. So the state
    alone knows nothing of the goal, state and belief together know it (also at p = H, the
    first frame of episode 2), copying the last reward is exact, and one latent is active."""
    H = 15
    data = synthetic(tasks=2, variations=10, lengths=(2 * H,), episode_len=H)
    data.goals[:, 1] = 0.5  # only the goal's x varies (z is constant already)
    data.next_rewards[:] = data.goals[:, 0]  # constant within a context
    belief = RewardMeanBelief(BeliefConfig(state_dim=S, latent_dim=3))
    result = probe_beliefs(belief, data, positions=(1, 5, H, H + 1))
    for p in (5, H, H + 1):
        assert result["goal_r2_state"][p] < 0.1  # noise
        assert result["goal_r2_joint"][p] > 0.8  # the reward mean is the goal's x
        assert result["goal_gain"][p] > 0.7
        assert result["goal_gain_mean"][p] > 0.7
        assert result["active_dims"][p] == 1
    assert result["reward_r2_copy"][5] == pytest.approx(1.0)
    assert result["reward_r2_copy"][H + 1] == pytest.approx(1.0)  # across the reset
    assert result["reward_r2_copy"][1] is None  # nothing seen yet
    assert result["reward_r2"][H] is None  # frame H - 1 ends episode 1: no transition
    for task in ("task-0", "task-1"):
        figures = result["per_task"][task]
        assert figures["goal_gain"][H] > 0.7 and figures["goal_r2_state"][H] < 0.1
        assert "accuracy" not in figures
    table = format_probe(result)
    assert "goal_gain" in table and "task-1: goal_r2_joint" in table


def test_goal_gain_is_zero_where_the_state_shows_the_goal():
    """The same rewards, but now the state carries the goal too: the belief adds nothing."""
    H = 15
    data = synthetic(tasks=1, variations=20, lengths=(2 * H,), episode_len=H)
    data.next_rewards[:] = data.goals[:, 0]
    data.states[:, :2] = data.goals[:, :2]
    result = probe_beliefs(RewardMeanBelief(BeliefConfig(state_dim=S, latent_dim=3)), data,
                           positions=(5, H))
    for p in (5, H):
        assert result["goal_r2_state"][p] > 0.95
        assert abs(result["goal_gain"][p]) < 0.05


def test_task_accuracy_stands_beside_the_states_own():
    """Rewards tell the task (reward level = task index), states are noise: the reward-mean
    belief reads the task and the state alone is near chance. With the task index written
    into the states, the state alone reads it too (a door's state shows the door)."""
    data = synthetic(tasks=3, variations=6, lengths=(30,))
    belief = RewardMeanBelief(BeliefConfig(state_dim=S, latent_dim=3))
    result = probe_beliefs(belief, data, positions=(5, 20))
    for p in (5, 20):
        assert result["accuracy"][p] >= 0.95 and result["accuracy_mean"][p] >= 0.95
        assert result["accuracy_state"][p] < 0.6 and result["accuracy_state_mean"][p] < 0.6
    assert "accuracy_state_mean" in format_probe(result)
    assert "accuracy_state" not in result["per_task"]["task-0"]
    task = np.repeat([int(t[-1]) for t in data.context_tasks], data.context_lengths)
    data.states[np.arange(len(task)), task] += 1.0  # state dimension k marks task k
    shown = probe_beliefs(belief, data, positions=(5, 20))
    for p in (5, 20):
        assert shown["accuracy_state"][p] == 1.0 and shown["accuracy_state_mean"][p] == 1.0


def test_a_goal_decoders_own_goal_is_scored_without_a_fit():
    """A belief whose goal decoder reads the goal's x off latent 0 (the reward mean, which is
    the goal's x here) and a fixed y and z: its decoded goal is exact once a reward is seen,
    the prior's is not; a model without a goal decoder has no such figures."""
    H = 15
    data = synthetic(tasks=1, variations=12, lengths=(2 * H,), episode_len=H)
    data.goals[:, 1] = 0.5
    data.next_rewards[:] = data.goals[:, 0]
    belief = RewardMeanBelief(BeliefConfig(state_dim=S, latent_dim=3, beta_goal=1.0,
                                           goal_dim=3))
    belief.set_normalization(goal_mean=[0.0, 0.25, 0.0], goal_std=[1.0, 1.0, 2.0])
    with torch.no_grad():  # raw goal = (W mu + b) * std + mean = (mu_0, 0.5, 0.5)
        head = belief.goal_decoder[-1]
        head.weight.zero_()
        head.weight[0, 0] = 1.0
        head.bias.copy_(torch.tensor([0.0, 0.25, 0.25]))
    result = probe_beliefs(belief, data, positions=(1, 5, H, H + 1))
    for p in (5, H, H + 1):
        assert result["goal_r2_decoded"][p] == pytest.approx(1.0, abs=1e-6)
        assert result["goal_error_decoded"][p] == pytest.approx(0.0, abs=1e-6)
    # at p = 1 nothing is seen: the decoded x is 0, off by the goal's x
    rms = float(np.sqrt((data.goals[data.context_starts, 0] ** 2).mean() / 3))
    assert result["goal_error_decoded"][1] == pytest.approx(rms, rel=1e-5)
    assert result["goal_r2_decoded"][1] < 0
    assert result["per_task"]["task-0"]["goal_r2_decoded"][H] == pytest.approx(1.0, abs=1e-6)
    assert "goal_error_decoded" in format_probe(result)
    plain = probe_beliefs(RewardMeanBelief(BeliefConfig(state_dim=S, latent_dim=3)), data,
                          positions=(5,))
    assert plain["goal_r2_decoded"][5] is None and plain["goal_error_decoded"][5] is None
    assert "goal_r2_decoded" not in format_probe(plain)


# ------------------------------------------------------------------ the ideal reward reader


def with_relabels(data: ContextData, reward_of) -> ContextData:
    """Every context's relabelled views: the goals of every other variation of its task, each
    with the rewards ``reward_of(goal, t)`` would give at step t (as ``craft collect --relabel``
    records them); the context's own rewards are made the same function of its own goal."""
    starts, lengths = data.context_starts, data.context_lengths
    own_goals = data.goals[starts]  # (C, 3)
    groups = data.context_groups
    variations = np.unique(groups)
    goal_of = {int(g): own_goals[np.flatnonzero(groups == g)[0]] for g in variations}
    k = len(variations) // len(set(data.context_tasks)) - 1
    n = len(data.states)
    data.relabel_rewards = np.full((n, k), np.nan, np.float32)
    data.relabel_goals = np.full((n, k, 3), np.nan, np.float32)
    data.relabel_groups = np.full((data.num_contexts, k), -1, np.int64)
    for c, (start, length) in enumerate(zip(starts, lengths, strict=True)):
        t = np.arange(length)
        frames = slice(start, start + length)
        data.next_rewards[frames] = reward_of(own_goals[c], t)
        others = [int(g) for g in variations if g != groups[c]
                  and data.context_tasks[np.flatnonzero(groups == g)[0]] == data.context_tasks[c]]
        for j, g in enumerate(others):
            data.relabel_rewards[frames, j] = reward_of(goal_of[g], t)
            data.relabel_goals[frames, j] = goal_of[g]
            data.relabel_groups[c, j] = g
    return data


def test_the_ideal_reward_reader_is_blind_until_the_rewards_depend_on_the_goal():
    """Rewards are 0 for the first 5 steps, then the sign of the goal's x: an ideal reader sees
    nothing at p <= 5 (every candidate agrees: its guess is the mean goal, R^2 0) and from
    p = 6 on keeps exactly the candidates whose x has the same sign; the goal's y, which no
    reward shows, stays at its mean among them."""
    H = 15
    data = synthetic(tasks=1, variations=12, lengths=(2 * H,), episode_len=H, seed=3)
    with_relabels(data, lambda goal, t: np.where(t < 5, 0.0, np.sign(goal[0])))
    data.relabel_groups[0, -1] = -1  # a padded view (fewer relabels) is never a candidate
    data.relabel_rewards[data.context_starts[0]:data.context_starts[0] + 2 * H, -1] = np.nan
    result = probe_beliefs(RewardMeanBelief(BeliefConfig(state_dim=S, latent_dim=3)), data,
                           positions=(1, 5, 6, H, H + 1))
    goals = data.goals[data.context_starts].astype(np.float64)  # (C, 3)
    for p in (1, 5):
        assert result["goal_blind"][p] == 1.0
        assert result["goal_r2_ideal"][p] == pytest.approx(0.0, abs=0.05)  # context 0: 1 fewer
    same_sign = np.sign(goals[:, 0])[:, None] == np.sign(goals[:, 0])[None, :]  # (C, C)
    expected = same_sign @ goals / same_sign.sum(1, keepdims=True)
    # context 0 lacks the candidate of its padded view; context 1 shares its variation
    lost = data.relabel_goals[data.context_starts[0], -1]
    keep = same_sign[0] & ~np.all(goals == lost, axis=1)
    expected[0] = goals[keep].mean(0)
    for p in (6, H, H + 1):
        assert result["goal_blind"][p] == 0.0
        assert result["goal_r2_ideal"][p] == pytest.approx(r2_score(goals, expected), abs=1e-9)
    assert 0.3 < result["goal_r2_ideal"][H] < 0.9  # x half known, y not at all
    assert result["per_task"]["task-0"]["goal_r2_ideal"][H] == result["goal_r2_ideal"][H]
    assert "goal_r2_ideal" in format_probe(result)
    alone = ideal_reward_figures(data, (5, H))  # the same figures without a belief
    for metric in ("goal_r2_ideal", "goal_blind"):
        assert alone[metric] == {p: result[metric][p] for p in (5, H)}
        assert alone["per_task"]["task-0"][metric][H] == result[metric][H]
    loose = ideal_reward_figures(data, (H,), tolerance=2.5)  # sign(x) differs by 2: blind
    assert loose["goal_blind"][H] == 1.0
    plain = synthetic(tasks=1, variations=12, lengths=(2 * H,), episode_len=H, seed=3)
    without = probe_beliefs(RewardMeanBelief(BeliefConfig(state_dim=S, latent_dim=3)), plain,
                            positions=(5, H))
    assert without["goal_r2_ideal"] == {5: None, H: None}
    assert "goal_r2_ideal" not in format_probe(without)
