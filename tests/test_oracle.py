"""``--belief oracle``: the hidden goal through the policy's belief input, an upper bound that
is labelled as one wherever it shows and refused where it would pass for a result."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import invoke_craft

from craft_data.benchmarks import load_benchmark
from craft_data.vector_env import MetaVectorEnv
from pipelines.rl import ORACLE_LABEL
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
