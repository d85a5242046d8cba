"""craft collect: the dataset it writes, read back by lerobot itself."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from conftest import SMALL, invoke_craft, run_craft, tiny_sizes

from craft_data.collection_store import CollectionError, read_settings
from craft_data.frames import data_files, read_columns
from craft_data.lerobot_io import open_dataset
from craft_data.rollout import run_meta_episode
from pipelines.collect import (
    AgentActor,
    CollectConfig,
    collect,
    load_tasks,
    meta_episode_specs,
)
from pipelines.rl.checkpoints import load_policy
from pipelines.rl.rollout import PolicyActor


def read_all(root) -> pa.Table:
    return pa.concat_tables(pq.read_table(f) for f in data_files(root))


def test_lerobot_opens_the_collection(small_collection):
    ds = open_dataset(small_collection)
    assert ds.num_episodes == 4 and ds.num_frames == 4 * 40
    assert ds.fps == 80 and ds.meta.robot_type == "sawyer"
    assert {t for t in ds.meta.tasks.index} == {"reach-v3", "push-v3"}
    for key, shape in [("observation.state", (39,)), ("observation.goal", (3,)),
                       ("action", (4,)), ("next.reward", (1,)), ("next.done", (1,)),
                       ("next.success", (1,))]:
        assert tuple(ds.features[key]["shape"]) == shape
    assert ds.features["next.done"]["dtype"] == "bool"
    assert ds.features["observation.state"]["dtype"] == "float32"
    frame = ds[45]
    assert frame["task"] in ("reach-v3", "push-v3")
    assert frame["observation.state"].shape == (39,)


def test_goal_hidden_in_state_and_recorded_apart(small_collection):
    cols = read_columns(small_collection, ["observation.state", "observation.goal"])
    assert np.all(cols["observation.state"][:, 36:39] == 0)
    assert np.all(np.linalg.norm(cols["observation.goal"], axis=1) > 0.05)
    # the hand moves: the states are real observations, not zeros
    assert np.ptp(cols["observation.state"][:, :3], axis=0).max() > 0.01


def test_meta_episode_columns(small_collection):
    cols = read_columns(small_collection, ["episode_index", "meta_episode_index",
                                           "episode_in_meta", "variation_index", "next.done",
                                           "frame_index", "action_noise"])
    ep = cols["episode_index"]
    assert list(np.unique(ep)) == [0, 1, 2, 3]
    # a meta-episode's episodes are consecutive, numbered 0..n_H-1 inside it
    assert list(cols["meta_episode_index"][::40]) == [0, 0, 1, 1]
    assert list(cols["episode_in_meta"][::40]) == [0, 1, 0, 1]
    assert np.all(cols["variation_index"] == 0)
    done = cols["next.done"].reshape(-1)
    assert done.sum() == 4 and np.all(done[39::40])  # episodes run the full max_steps
    assert np.all(cols["frame_index"][::40] == 0)
    assert np.all(cols["action_noise"] == 0)


def test_settings_recorded_for_provenance(small_collection):
    settings = json.loads((small_collection / "meta" / "craft_collection.json").read_text())
    assert settings["benchmark"] == SMALL["benchmark"] and settings["seed"] == 0
    assert settings["tasks"] == {"reach-v3": "train", "push-v3": "train"}
    assert not (small_collection / ".craft").exists()  # recovery state gone once complete


def test_same_frames_whatever_the_worker_count(small_collection, tmp_path):
    other = tmp_path / "one-worker"
    collect(CollectConfig(out=other, workers=1, **SMALL), show_progress=False)
    a, b = read_all(small_collection), read_all(other)
    assert a.equals(b)


def test_noise_cycles_and_random_policy(tmp_path):
    out = tmp_path / "noisy"
    collect(CollectConfig(out=out, benchmark="reach-v3", split="train", variations=2,
                          meta_episodes=2, episodes_per_meta=1, max_steps=30,
                          noise=(0.0, 0.5), workers=1, record_actions=False),
            show_progress=False)
    cols = read_columns(out, ["action_noise", "meta_episode_index"])
    assert list(cols["action_noise"].reshape(-1)[::30]) == [0.0, 0.5, 0.0, 0.5]
    assert "action" not in pq.read_schema(data_files(out)[0]).names

    rand = tmp_path / "random"
    collect(CollectConfig(out=rand, benchmark="reach-v3", split="train", variations=1,
                          episodes_per_meta=1, max_steps=30, policy="random", workers=1),
            show_progress=False)
    actions = read_columns(rand, ["action"])["action"]
    assert actions.min() < -0.5 and actions.max() > 0.5  # uniform over [-1, 1]


def test_info_json(small_collection):
    out = run_craft("info", small_collection, "--json").stdout
    info = json.loads(out)
    assert {"episodes", "frames", "fps", "features", "tasks"} <= set(info)
    assert info["episodes"] == 4 and info["frames"] == 160 and info["fps"] == 80
    assert set(info["tasks"]) == {"reach-v3", "push-v3"}
    rewards = read_columns(small_collection, ["next.reward", "task_index"])
    reach = rewards["next.reward"][rewards["task_index"] == 0].sum() / 2
    assert info["tasks"]["reach-v3"]["episodes"] == 2
    assert info["tasks"]["reach-v3"]["mean_return"] == pytest.approx(reach, rel=1e-5)
    assert 0.0 <= info["tasks"]["push-v3"]["success_rate"] <= 1.0
    text = invoke_craft("info", small_collection).stdout
    assert "reach-v3" in text and "4 episodes" in text


@pytest.mark.parametrize("args, message", [
    (["--benchmark", "ML11"], "valid: ML10, ML45, MT50"),
    (["--benchmark", "reach-v3,ML10"], "task names only"),
    (["--variations", "0"], "1..50"),
    (["--variations", "51"], "1..50"),
    (["--noise", "0,-0.1"], ">= 0"),
    (["--noise", "abc"], "comma-separated numbers"),
    (["--policy", "expert"], "neither scripted nor random nor a craft finetune run"),
    (["--split", "val"], "valid: train, test, all"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, args, message):
    out = tmp_path / "out"
    result = invoke_craft("collect", out, "--benchmark", "reach-v3", *args)
    assert result.exit_code == 2, result.output
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_existing_out_is_refused(tmp_path, small_collection):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    result = invoke_craft("collect", foreign, "--benchmark", "reach-v3")
    assert result.exit_code == 2 and "not a craft collection" in result.stderr
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]

    before = sorted(p.relative_to(small_collection) for p in small_collection.rglob("*"))
    args = ["collect", small_collection, "--benchmark", SMALL["benchmark"], "--split", "train",
            "--variations", "1", "--episodes-per-meta", "2", "--max-steps", "40"]
    result = invoke_craft(*args)
    assert result.exit_code == 2 and "--resume" in result.stderr
    result = invoke_craft(*args[:-1], "50", "--resume")
    assert result.exit_code == 2 and "max_steps 40 (asked 50)" in result.stderr
    assert invoke_craft(*args, "--resume").stdout.strip().endswith("already complete")
    assert sorted(p.relative_to(small_collection) for p in small_collection.rglob("*")) == before


# -- a trained agent as the collection's policy ---------------------------------------------------

AGENT_COLLECTION = dict(benchmark="reach-v3", split="train", variations=2, meta_episodes=1,
                        episodes_per_meta=2, max_steps=12, relabel=1)


@pytest.fixture(scope="module")
def craft_agent(tmp_path_factory):
    """A tiny finetune run whose agent acts on a CRAFT belief: the belief's context matters."""
    run = tmp_path_factory.mktemp("agent") / "run"
    result = invoke_craft(
        "finetune", "--out", run, "--belief", "craft", "--belief-mode", "scratch",
        "--frames", "96", "--benchmark", "reach-v3", "--num-envs", "2",
        "--episodes-per-meta", "2", "--max-steps", "12", "--workers", "1", "--quiet",
        "--elbo", "updates=1", "--elbo", "batch_size=2",
        *[f"--model={k}={v}" for k, v in tiny_sizes("craft").items()])
    assert result.exit_code == 0, result.output
    return run


@pytest.fixture(scope="module")
def agent_collection(craft_agent, tmp_path_factory):
    """What the agent plays without noise."""
    out = tmp_path_factory.mktemp("played") / "agent"
    collect(CollectConfig(out=out, policy=str(craft_agent), workers=1, **AGENT_COLLECTION),
            show_progress=False)
    return out


def test_an_agent_collects_what_it_does_in_its_rollouts(craft_agent, agent_collection):
    """Replayed through the agent as finetune plays it (its belief stepped on the recorded
    states, rewards and actions), every recorded action is the agent's mean action."""
    keys = ["observation.state", "observation.goal", "action", "next.reward", "next.done",
            "meta_episode_index", "next.reward_relabel"]
    cols = read_columns(agent_collection, keys)
    agent, belief = load_policy(craft_agent, torch.device("cpu"))
    assert belief is not None and belief.model_type == "craft"
    T = 2 * 12
    for m in range(2):
        rows = slice(m * T, (m + 1) * T)
        assert np.all(cols["meta_episode_index"][rows] == m)
        states, goals = cols["observation.state"][rows], cols["observation.goal"][rows]
        actions, rewards = cols["action"][rows], cols["next.reward"][rows].reshape(-1)
        ends = cols["next.done"][rows].reshape(-1)
        actor = PolicyActor(agent, belief, torch.device("cpu"))
        actor.begin(1, [0])
        beliefs = []
        for t in range(T):
            decision = actor.act(states[t][None], goals[t][None])
            assert np.allclose(np.clip(decision.action[0], -1, 1), actions[t], atol=1e-5), t
            beliefs.append(decision.belief[0])
            actor.observe(rewards[t:t + 1], ends[t:t + 1], actions[t][None])
        assert not np.allclose(beliefs[0], beliefs[-1])  # the belief moved along the context
    assert np.all(cols["observation.state"][:, 36:39] == 0)
    relabelled = cols["next.reward_relabel"].reshape(-1)  # as for any policy: another goal's
    assert relabelled.shape == (2 * T,)
    assert not np.allclose(relabelled, cols["next.reward"].reshape(-1))
    agent_record = read_settings(agent_collection)["agent"]
    assert agent_record["belief"] == "craft" and agent_record["checkpoint"].startswith("step-")


def test_an_agents_actions_take_the_noise_and_nothing_else(craft_agent, agent_collection):
    """Played here, not in a worker: the same frames as the collection's without noise, the
    same again on a second play, and other actions (from the spec's seed) with noise."""
    def play(noise: tuple[float, ...]) -> dict[str, np.ndarray]:
        config = CollectConfig(out=agent_collection, policy=str(craft_agent), noise=noise,
                               **AGENT_COLLECTION)
        spec = meta_episode_specs(config, load_tasks(config))[0]
        return run_meta_episode(spec, AgentActor(craft_agent))

    collected = read_columns(agent_collection, ["action", "meta_episode_index"])
    first = collected["meta_episode_index"].reshape(-1) == 0
    exact, noisy, again = play((0.0,)), play((0.5,)), play((0.5,))
    assert np.array_equal(exact["action"], collected["action"][first])
    assert np.array_equal(noisy["action"], again["action"])
    assert not np.allclose(noisy["action"], exact["action"])
    assert np.array_equal(noisy["observation.state"][0], exact["observation.state"][0])


def test_resume_refuses_an_agent_whose_checkpoint_moved(craft_agent, agent_collection,
                                                        tmp_path):
    out = tmp_path / "played"
    shutil.copytree(agent_collection, out)
    config = dict(out=out, policy=str(craft_agent), workers=1, **AGENT_COLLECTION)
    result = collect(CollectConfig(**config, resume=True), show_progress=False)
    assert result.meta_episodes == 0  # the same agent: the collection is complete
    settings_file = out / "meta" / "craft_collection.json"
    settings = json.loads(settings_file.read_text())
    assert settings["agent"]["checkpoint"] != "step-0000001"
    settings["agent"]["checkpoint"] = "step-0000001"  # played by an earlier checkpoint
    settings_file.write_text(json.dumps(settings))
    with pytest.raises(CollectionError, match="agent"):
        collect(CollectConfig(**config, resume=True), show_progress=False)
