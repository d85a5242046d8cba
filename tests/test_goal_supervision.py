"""Goal supervision: a belief that also decodes its context's hidden goal while pretraining.

`craft pretrain --goal-weight W` adds W * goal_mse to the ELBO (the belief's ``beta_goal``):
every output decodes the normalised ``observation.goal`` of its context from its sampled
belief. Only training reads goals; the model infers from states and rewards as before.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import invoke_craft, tiny_sizes
from safetensors.torch import load_file
from test_contexts import foreign_dataset

from craft_data.contexts import load_contexts, sample_windows
from craft_model import build_belief, load_belief
from pipelines.pretrain import RESUME_BEFORE, RESUME_IDENTITY, PretrainConfig, pretrain
from pipelines.rl.belief_updates import ELBOConfig, MetaEpisodeBuffer, elbo_updates
from pipelines.run_dir import check_same_settings


def goal_model(model: str = "gru", **kw):
    return build_belief(model, state_dim=4, **{"beta_goal": 1.0, "goal_dim": 3,
                                               **tiny_sizes(model), **kw})


def reward_batch(rng: np.random.Generator, batch: int = 16, frames: int = 20) -> dict:
    """Contexts whose rewards spell the goal out, one coordinate after another, over states of
    noise: only the rewards tell it."""
    goals = rng.normal(size=(batch, 1, 3)).astype(np.float32)
    states = rng.normal(size=(batch, frames, 4)).astype(np.float32)
    rewards = goals[:, 0, np.arange(frames) % 3]
    resets = np.zeros((batch, frames), bool)
    resets[:, 0] = True
    return {"states": torch.from_numpy(states), "next_rewards": torch.from_numpy(rewards),
            "resets": torch.from_numpy(resets),
            "goals": torch.from_numpy(np.repeat(goals, frames, axis=1))}


def test_the_goal_term_needs_a_goal_size_and_a_weight_at_least_zero():
    with pytest.raises(ValueError, match="goal_dim must be > 0"):
        build_belief("gru", state_dim=4, beta_goal=1.0)
    with pytest.raises(ValueError, match="beta_goal must be a number >= 0"):
        build_belief("gru", state_dim=4, beta_goal=-1.0, goal_dim=3)
    with pytest.raises(ValueError, match="goal_mean is for a model that decodes the goal"):
        build_belief("gru", state_dim=4, goal_mean=[0.0, 0.0, 0.0])
    assert build_belief("gru", state_dim=4).goal_decoder is None  # the paper's ELBO: no head


@pytest.mark.parametrize("model", ["craft", "gru"])
def test_the_loss_adds_the_weighted_goal_term_and_needs_goals(model):
    belief = goal_model(model, beta_goal=2.5)
    belief.set_normalization(goal_mean=[1.0, 2.0, 3.0], goal_std=[2.0, 2.0, 2.0])
    batch = reward_batch(np.random.default_rng(0), batch=3, frames=12)
    torch.manual_seed(0)
    out = belief.elbo(batch)
    cfg = belief.config
    expected = cfg.beta_reward * out["reward_mse"] + cfg.beta_kl * out["kl"] + 2.5 * out[
        "goal_mse"]
    assert torch.allclose(out["loss"], expected)
    # the term is the normalised goal's error, from the same sampled beliefs
    torch.manual_seed(0)
    head = belief.goal_decoder[-1]
    with torch.no_grad():
        head.weight.zero_()
        head.bias.zero_()  # predicts the mean: the error is the normalised goal's square
    out = belief.elbo(batch)
    target = (batch["goals"][:, 1:] - torch.tensor([1.0, 2.0, 3.0])) / 2.0
    assert float(out["goal_mse"].detach()) == pytest.approx(float((target ** 2).mean()),
                                                           rel=1e-5)
    with pytest.raises(ValueError, match="elbo batch needs 'goals'"):
        belief.elbo({k: v for k, v in batch.items() if k != "goals"})
    with pytest.raises(ValueError, match="goals must be"):
        belief.elbo({**batch, "goals": batch["goals"][..., :2]})


def test_unknown_goals_are_left_out_and_a_model_without_the_head_ignores_goals():
    belief = goal_model()
    batch = reward_batch(np.random.default_rng(1), batch=4, frames=10)
    unknown = batch["goals"].clone()
    unknown[2:] = float("nan")  # two contexts from a source without goals
    with torch.no_grad():  # the head predicts the mean goal: its error is the goal's square
        belief.goal_decoder[-1].weight.zero_()
        belief.goal_decoder[-1].bias.zero_()
    partial = belief.elbo({**batch, "goals": unknown})
    assert torch.isfinite(partial["loss"])
    # the goal term is that of the first two rows alone
    known = batch["goals"][:2, 1:]
    expected = float((known ** 2).mean())
    assert float(partial["goal_mse"].detach()) == pytest.approx(expected, rel=1e-5)
    plain = build_belief("gru", state_dim=4, **tiny_sizes("gru"))
    torch.manual_seed(0)
    with_goals = plain.elbo(batch)
    torch.manual_seed(0)
    without = plain.elbo({k: v for k, v in batch.items() if k != "goals"})
    assert "goal_mse" not in with_goals
    assert torch.equal(with_goals["loss"], without["loss"])


def test_supervision_teaches_the_encoder_a_goal_only_the_rewards_reveal():
    """A head on an uninformed latent cannot beat the goal's variance (1 when normalised):
    falling well below it, the latent carries what the rewards say of the goal."""
    torch.manual_seed(0)
    belief = goal_model(beta_kl=0.0, beta_reward=0.0)
    optimizer = torch.optim.Adam(belief.parameters(), lr=1e-2)
    rng = np.random.default_rng(0)
    losses = []
    for _ in range(300):
        out = belief.elbo(reward_batch(rng))
        optimizer.zero_grad()
        out["loss"].backward()
        optimizer.step()
        losses.append(float(out["goal_mse"].detach()))
    assert np.mean(losses[:10]) > 0.8
    assert np.mean(losses[-20:]) < 0.6  # the first outputs have seen too few rewards


def test_pretrain_with_goal_weight_records_trains_and_loads(reach4, tmp_path):
    config = PretrainConfig(datasets=[str(reach4)], out=tmp_path / "run", belief="gru",
                            steps=4, batch_size=2, context_len=30, log_every=2,
                            checkpoint_every=2, val_fraction=0.5, goal_weight=3.0,
                            model={"hidden_size": 16}, show_progress=False, device="cpu")
    run = pretrain(config)
    recorded = json.loads((run / "config.json").read_text())
    assert recorded["goal_weight"] == 3.0
    assert recorded["model_config"]["beta_goal"] == 3.0
    assert recorded["model_config"]["goal_dim"] == 3
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert all("goal_mse" in x for x in lines if "loss" in x)
    assert any("val_goal_mse" in x for x in lines)
    weights = load_file(str(run / "checkpoints" / "last" / "model.safetensors"))
    assert {"goal_decoder.0.weight", "goal_mean", "goal_std"} <= set(weights)
    # the head decodes against the training contexts' goal statistics
    data = load_contexts([reach4], with_goals=True)
    belief = load_belief(run)
    assert belief.goal_decoder is not None
    goals = data.goals.astype(np.float64)
    assert np.all(belief.goal_mean.numpy() >= goals.min(0) - 1e-6)
    assert np.all(belief.goal_mean.numpy() <= goals.max(0) + 1e-6)
    assert np.all(belief.goal_std.numpy() > 0)
    # inference reads no goal: step and infer run as for any belief
    cache = belief.start(1)
    mu, _ = belief.step(cache, torch.zeros(1, 39), torch.zeros(1), torch.ones(1, dtype=bool))
    assert mu.shape == (1, belief.config.latent_dim)
    # a resume with another weight is another run
    other = PretrainConfig(**{**vars(config), "goal_weight": 1.0, "resume": True})
    with pytest.raises(ValueError, match="goal_weight 3.0 \\(asked 1.0\\)"):
        check_same_settings(run, other.to_json(), RESUME_IDENTITY, RESUME_BEFORE)


def test_goal_weight_refusals_are_one_line(reach4, tmp_path):
    foreign = foreign_dataset(tmp_path / "foreign", images=False)
    result = invoke_craft("pretrain", foreign, "--out", tmp_path / "run", "--steps", 1,
                          "--goal-weight", 1, "--state-key", "observation.environment_state",
                          "--belief", "gru", "--quiet")
    assert result.exit_code == 2
    assert "has no 'observation.goal' column" in result.output
    assert str(foreign) in result.output
    assert not (tmp_path / "run" / "checkpoints").exists()
    for flags, message in ((["--goal-weight", "-1"], "--goal-weight must be >= 0"),
                           (["--goal-weight", "1", "--model", "beta_goal=2"],
                            "give the goal's weight once")):
        result = invoke_craft("pretrain", reach4, "--out", tmp_path / "other", "--steps", 1,
                              *flags, "--quiet")
        assert result.exit_code == 2 and message in result.output, result.output


def test_finetune_keeps_goals_for_a_goal_supervised_belief():
    """Online ELBO updates (--belief-mode finetune) decode the goals of the agent's own
    meta-episodes, which meta-training knows, as pretraining did."""
    buffer = MetaEpisodeBuffer(capacity=3, frames=20, with_actions=False, episode_len=10,
                               with_goals=True)
    rng = np.random.default_rng(0)
    goals = []
    for k in range(2):
        goal = rng.normal(size=3).astype(np.float32)
        goals.append(goal)
        buffer.add(rng.normal(size=(20, 39)).astype(np.float32),
                   rng.normal(size=20).astype(np.float32), None, f"task-{k}",
                   np.repeat(goal[None], 20, 0))
    window = buffer.sample(4, 20, np.random.default_rng(1))
    for row in range(4):
        assert any(np.array_equal(window.goals[row], np.repeat(g[None], 20, 0)) for g in goals)
    belief = build_belief("gru", state_dim=39, beta_goal=1.0, goal_dim=3, **tiny_sizes("gru"))
    optimizer = torch.optim.Adam(belief.parameters(), lr=1e-3)
    losses = elbo_updates(belief, optimizer, buffer, ELBOConfig(updates=2, batch_size=2), rng,
                          torch.device("cpu"))
    assert losses["goal_mse"] > 0
    assert MetaEpisodeBuffer(3, 20, False, 10).data.goals is None  # no head, no goals kept
    assert sample_windows(buffer.data, np.arange(2), 1, 5, rng).goals.shape == (1, 5, 3)
