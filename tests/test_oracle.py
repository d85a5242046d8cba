"""``--belief oracle``: the hidden goal through the policy's belief input, an upper bound that
is labelled as one wherever it shows and refused where it would pass for a result."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import invoke_craft
from safetensors.torch import load_file

from craft_data.benchmarks import load_benchmark
from craft_data.vector_env import Assignment, MetaVectorEnv
from craft_model.configuration_policy import PolicyConfig
from pipelines.rl import ORACLE_LABEL, oracle_label
from pipelines.rl.checkpoints import load_policy
from pipelines.rl.evaluate import EvaluateConfig, evaluate
from pipelines.rl.finetune import FinetuneConfig, finetune
from pipelines.rl.rollout import PolicyActor, play

CPU = torch.device("cpu")
TINY = dict(benchmark="reach-v3", num_envs=2, episodes_per_meta=2, max_steps=12, workers=1,
            checkpoint_every=1, show_progress=False)


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory):
    return finetune(FinetuneConfig(out=tmp_path_factory.mktemp("runs") / "oracle-s0",
                                   belief="oracle", frames=96, **TINY))


def test_the_oracle_acts_on_the_hidden_goal_through_the_belief_input(oracle_run):
    config = json.loads((oracle_run / "config.json").read_text())
    assert config["belief"] == "oracle" and config["belief_config"] is None
    assert config["policy_config"]["belief_input"] == "goal"
    assert config["policy_config"]["belief_dim"] == 3
    agent, belief = load_policy(oracle_run, CPU)
    assert belief is None
    tasks = list(load_benchmark("reach-v3", "train", 3, 0))
    with MetaVectorEnv(tasks, num_envs=2, workers=1, episodes_per_meta=2, max_steps=6) as venv:
        rollout = play(venv, PolicyActor(agent, None, CPU, sample=True))
    np.testing.assert_array_equal(rollout.beliefs, rollout.goals)  # what the policy read
    assert np.all(rollout.states[:, :, 36:] == 0)  # the state itself still hides it
    # its value bootstraps on the goal too: a finite V at the state the meta-episode reached
    assert rollout.bootstrap_value.shape == (2,) and np.isfinite(rollout.bootstrap_value).all()


def test_the_oracle_is_labelled_in_reports_and_tables(oracle_run, tmp_path):
    report = evaluate(EvaluateConfig(out=tmp_path / "report", run=oracle_run, variations=1,
                                     workers=1, num_envs=2, show_progress=False))
    assert report["config"]["oracle"] is True
    assert f"**{ORACLE_LABEL}**" in (tmp_path / "report" / "report.md").read_text()
    table = tmp_path / "table.md"
    assert invoke_craft("compare", oracle_run, "--out", table).exit_code == 0
    assert f"oracle-s0 [{ORACLE_LABEL}] (n=1)" in table.read_text()


def test_the_oracle_is_refused_where_it_would_pass_for_a_result(oracle_run, tmp_path):
    for args in (["evaluate", oracle_run, "--out", tmp_path / "official", "--official"],
                 ["push", oracle_run, "--repo-id", "someone/oracle"],
                 ["push", oracle_run / "checkpoints" / "last", "--repo-id", "someone/oracle"],
                 ["finetune", "--out", tmp_path / "ft", "--belief", "oracle", "--belief-init",
                  oracle_run]):
        result = invoke_craft(*args)
        assert result.exit_code == 2, (args, result.output)
        (line,) = result.output.strip().splitlines()
        assert "oracle" in line
    assert not (tmp_path / "official").exists() and not (tmp_path / "ft").exists()


def test_the_ppo_preset_reaches_the_agent_and_its_optimiser(tmp_path):
    run = finetune(FinetuneConfig(out=tmp_path / "sdvt", belief="oracle", frames=48,
                                  ppo={"preset": "sdvt"}, **TINY))
    config = json.loads((run / "config.json").read_text())
    assert config["ppo"]["update_epochs"] == 5 and config["ppo"]["value_loss"] == "clipped_huber"
    assert config["policy_config"]["std_range"] == [0.5, 1.5]
    assert config["policy_config"]["normalize_belief"] is True
    state = torch.load(run / "checkpoints" / "last" / "trainer_state.pt", weights_only=True)
    assert state["optimizer"]["param_groups"][0]["eps"] == 1e-8
    agent, _ = load_policy(run, CPU)
    assert agent.belief_norm is not None and agent.belief_norm.count > 1  # updated on goals


@pytest.fixture(scope="module")
def noisy_oracle_run(tmp_path_factory):
    return finetune(FinetuneConfig(out=tmp_path_factory.mktemp("runs") / "noisy-s0",
                                   belief="oracle", oracle_noise=0.05, frames=96, **TINY))


def errors_seen(rollout) -> np.ndarray:
    """(T, N, 3): what the policy read minus the hidden goal."""
    return rollout.beliefs - rollout.goals


def test_a_noisy_oracle_sees_the_goal_through_one_error_per_meta_episode(noisy_oracle_run):
    agent, _ = load_policy(noisy_oracle_run, CPU)
    assert agent.config.goal_noise == 0.05
    tasks = list(load_benchmark("reach-v3", "train", 3, 0))
    assigned = [Assignment(0, k % 3, seed=100 + k) for k in range(4)]
    with MetaVectorEnv(tasks, num_envs=4, workers=1, episodes_per_meta=2, max_steps=6) as venv:
        first = errors_seen(play(venv, PolicyActor(agent, None, CPU), assigned))
        again = errors_seen(play(venv, PolicyActor(agent, None, CPU), assigned))
        actor = PolicyActor(agent, None, CPU)
        drawn = [errors_seen(play(venv, actor)) for _ in range(2)]
        actor.seed_goal_noise(0, 1)
        seeded = errors_seen(play(venv, actor))
        actor.seed_goal_noise(0, 1)
        np.testing.assert_allclose(errors_seen(play(venv, actor)), seeded, atol=1e-6)
    for error in (first, *drawn):
        # the same error at every step of a meta-episode, across the episode reset ...
        np.testing.assert_allclose(error, np.broadcast_to(error[:1], error.shape), atol=1e-6)
        # ... another in every meta-episode, of the size asked
        assert len({tuple(e.round(6)) for e in error[0]}) == 4
        assert 0.001 < np.abs(error).max() < 0.25
    np.testing.assert_array_equal(first, again)  # assigned meta-episodes: from their seeds
    assert not np.allclose(drawn[0], drawn[1])  # drawn ones: new errors each time, ...
    assert not np.allclose(drawn[0], seeded)  # ... from the stream finetune seeds per update
    exact, _ = load_policy(finetune(FinetuneConfig(
        out=noisy_oracle_run.parent / "exact", belief="oracle", frames=48, **TINY)), CPU)
    assert exact.config.goal_noise == 0.0


def test_a_resumed_noisy_oracle_draws_the_errors_it_would_have_drawn(tmp_path):
    whole = finetune(FinetuneConfig(out=tmp_path / "whole", belief="oracle", oracle_noise=0.05,
                                    frames=144, **TINY))
    part = FinetuneConfig(out=tmp_path / "part", belief="oracle", oracle_noise=0.05, frames=96,
                          **TINY)
    finetune(part)
    finetune(FinetuneConfig(**{**vars(part), "frames": 144, "resume": True}))
    wa, wb = (load_file(str(r / "checkpoints" / "last" / "policy.safetensors"))
              for r in (whole, part.out))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    with pytest.raises(ValueError, match=r"oracle_noise 0.05 \(asked 0.1\)"):
        finetune(FinetuneConfig(**{**vars(part), "oracle_noise": 0.1, "resume": True}))


def test_a_noisy_oracle_is_labelled_with_its_error(noisy_oracle_run, tmp_path):
    report = evaluate(EvaluateConfig(out=tmp_path / "report", run=noisy_oracle_run,
                                     variations=1, workers=1, num_envs=2, show_progress=False))
    assert report["config"]["oracle"] is True and report["config"]["oracle_noise"] == 0.05
    label = oracle_label(0.05)
    assert label == "oracle (goal given, error std 0.05 m)"
    assert f"**{label}**" in (tmp_path / "report" / "report.md").read_text()
    table = tmp_path / "table.md"
    assert invoke_craft("compare", noisy_oracle_run, "--out", table).exit_code == 0
    assert f"noisy-s0 [{label}] (n=1)" in table.read_text()


@pytest.mark.parametrize(("options", "message"), [
    ({"belief": "none", "oracle_noise": 0.05}, "needs --belief oracle, got --belief none"),
    ({"belief": "oracle", "oracle_noise": -0.05}, "--oracle-noise must be >= 0"),
])
def test_oracle_noise_is_refused_where_it_means_nothing(options, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        FinetuneConfig(out=tmp_path / "run", **options, **TINY)
    with pytest.raises(ValueError, match="needs belief_input 'goal'"):
        PolicyConfig(state_dim=4, action_dim=2, belief_dim=3, goal_noise=0.05)
