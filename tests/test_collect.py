"""craft collect: the dataset it writes, read back by lerobot itself."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import SMALL, invoke_craft, run_craft

from craft_data.frames import data_files, read_columns
from craft_data.lerobot_io import open_dataset
from pipelines.collect import CollectConfig, collect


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
    (["--policy", "expert"], "valid: scripted, random"),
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
