"""craft import-mcap / export-mcap: real MCAP files (the mcap writer and reader), real LeRobot
datasets, a real (tiny) pretraining run and belief."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import invoke_craft
from mcap.reader import make_reader
from mcap.writer import Writer
from test_pretrain import tiny

from craft_data.frames import read_columns, read_info, read_tasks
from craft_model import arrival_rewards, load_belief
from pipelines.mcap_import import ImportConfig, import_mcap
from pipelines.pretrain import pretrain

FPS = 80
PERIOD_NS = 1_000_000_000 // FPS  # 12.5 ms; rewards align within 6.25 ms
T0 = 1_700_000_000_000_000_000  # a wall-clock epoch, as robot logs have
STATE_SCHEMA = {"type": "object", "properties": {
    "header": {"type": "object"}, "name": {"type": "string"},
    "pose": {"type": "object"}, "joints": {"type": "array"}}}
FLAGS = ["--state-topic", "/robot/state", "--state-field", "pose.position,joints",
         "--reward-topic", "/robot/reward", "--reward-field", "reward.value",
         "--success-topic", "/robot/status", "--success-field", "flags.0"]


def write_recording(path, segments, start_ns=T0, skip_reward=(), late_reward=(), markers=None,
                    seed=0):
    """An MCAP log: states at 80 Hz in ``segments`` (numbers of states) separated by 3 s pauses.

    /robot/state has a JSON schema, /robot/reward and /robot/status none; rewards and statuses
    come 3 ms after their state, except at ``skip_reward`` (none) and ``late_reward`` (7 ms:
    out of reach). ``markers``: state number -> message on /episode at its log time. Returns
    the states (n, 7) and rewards (n,) as float64 and success (n,), in log-time order, with a
    boolean mask of the states whose reward is in reach.
    """
    rng = np.random.default_rng(seed)
    states, rewards, success, reachable = [], [], [], []
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("robot.State", "jsonschema",
                                        json.dumps(STATE_SCHEMA).encode())
        state_ch = writer.register_channel("/robot/state", "json", schema)
        reward_ch = writer.register_channel("/robot/reward", "json", 0)  # no schema
        status_ch = writer.register_channel("/robot/status", "json", 0)
        marker_ch = writer.register_channel("/episode", "json", 0)
        t, i = start_ns, 0
        for n in segments:
            for _ in range(n):
                pos = rng.standard_normal(3).round(6)
                joints = rng.uniform(-3, 3, 4)
                reward = float(-np.linalg.norm(pos))
                ok = bool(reward > -1.0)
                msg = {"header": {"seq": i}, "name": "arm",
                       "pose": {"position": dict(zip("xyz", pos.tolist(), strict=True))},
                       "joints": joints.tolist()}
                writer.add_message(state_ch, t, json.dumps(msg).encode(), t)
                if markers and i in markers:
                    writer.add_message(marker_ch, t, json.dumps(markers[i]).encode(), t)
                delay = 7_000_000 if i in late_reward else 3_000_000
                if i not in skip_reward:
                    writer.add_message(reward_ch, t + delay,
                                       json.dumps({"reward": {"value": reward}}).encode(), t)
                writer.add_message(status_ch, t + 3_000_000,
                                   json.dumps({"flags": [ok, False]}).encode(), t)
                states.append(np.r_[pos, joints])
                rewards.append(reward)
                success.append(ok)
                reachable.append(i not in skip_reward and i not in late_reward)
                t += PERIOD_NS
                i += 1
            t += 3_000_000_000
        writer.finish()
    return np.array(states), np.array(rewards), np.array(success), np.array(reachable)


def read_mcap(path) -> dict[str, list]:
    """topic -> [(log_time, decoded message)], with the channels' schema encodings."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            out.setdefault(channel.topic, []).append((message.log_time,
                                                      json.loads(message.data)))
    return out


def dataset_columns(root, *extra):
    cols = read_columns(root, ["observation.state", "next.reward", "episode_index", *extra])
    episode = cols["episode_index"].reshape(-1)
    return cols, np.bincount(episode).tolist()


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Two files: one with two segments (a gap split) and two unreachable rewards; one with an
    episode and a lone state after a pause (an episode of one frame: left out)."""
    folder = tmp_path_factory.mktemp("logs")
    a = write_recording(folder / "a.mcap", [30, 25], skip_reward={10}, late_reward={20})
    b = write_recording(folder / "b.mcap", [20, 1], start_ns=T0 + 10**12, seed=1)
    out = folder / "dataset"
    result = invoke_craft("import-mcap", folder / "a.mcap", folder / "b.mcap", out, *FLAGS)
    assert result.exit_code == 0, result.output
    return folder, out, [a, b], result.stdout


def test_import_reads_fields_aligns_rewards_and_splits_episodes(recording):
    folder, out, parts, stdout = recording
    keep = np.concatenate([p[3] for p in parts])
    keep[-1] = False  # the one-frame episode
    states = np.concatenate([p[0] for p in parts])[keep].astype(np.float32)
    rewards = np.concatenate([p[1] for p in parts])[keep].astype(np.float32)
    success = np.concatenate([p[2] for p in parts])[keep]
    cols, lengths = dataset_columns(out, "next.success", "next.done", "timestamp")
    assert lengths == [28, 25, 20]  # 30 - 2 dropped | the 3 s pause | the second file
    np.testing.assert_array_equal(cols["observation.state"], states)
    np.testing.assert_array_equal(cols["next.reward"].reshape(-1), rewards)
    np.testing.assert_array_equal(cols["next.success"].reshape(-1), success)
    done = cols["next.done"].reshape(-1)
    assert np.flatnonzero(done).tolist() == [27, 52, 72]
    info = read_info(out)
    assert info["fps"] == FPS and "action" not in info["features"]
    assert info["features"]["observation.state"]["names"] == [
        "pose.position.x", "pose.position.y", "pose.position.z",
        "joints.0", "joints.1", "joints.2", "joints.3"]
    assert set(read_tasks(out).values()) == {"recording"}
    meta = json.loads((out / "meta" / "craft_import.json").read_text())
    summary = meta["summary"]
    assert summary["messages"] == {"/robot/state": 76, "/robot/reward": 75,
                                   "/robot/status": 76}
    assert (summary["dropped_no_reward"], summary["frames"], summary["episodes"]) == (2, 73, 3)
    assert summary["short_episodes"] == 1
    assert abs(summary["state_rate_hz"] - FPS) < 1e-6
    assert [e["file"].rsplit("/", 1)[-1] for e in meta["episodes"]] == ["a.mcap"] * 2 + [
        "b.mcap"]
    assert meta["episodes"][1]["start_log_time_ns"] == T0 + 30 * PERIOD_NS + 3 * 10**9
    assert meta["settings"]["episode_gap_s"] == 1.0
    assert "wrote 3 episodes, 73 frames of a 7-d state" in stdout
    assert ("states dropped: 2 without a reward in reach, 0 without a success; one-frame "
            "episodes left out: 1") in stdout
    assert not list(folder.glob(".*craft-importing"))


def test_episode_topic_split_and_list_index(tmp_path):
    path = tmp_path / "log.mcap"
    states, _, _, _ = write_recording(path, [12], markers={5: {"task": "pick-cube"}})
    result = import_mcap(ImportConfig(
        files=[path], out=tmp_path / "ds", state_topic="/robot/state",
        state_field="joints.2,pose.position.z", reward_topic="/robot/reward",
        reward_field="reward.value", episode_topic="/episode", task_field="task",
        task="before"))
    assert (result.episodes, result.frames, result.state_dim) == (2, 12, 2)
    cols, lengths = dataset_columns(tmp_path / "ds", "task_index")
    assert lengths == [5, 7]  # the marker at state 5's log time starts the second episode
    np.testing.assert_array_equal(cols["observation.state"],
                                  states[:, [5, 2]].astype(np.float32))
    tasks = read_tasks(tmp_path / "ds")
    assert [tasks[int(i)] for i in cols["task_index"].reshape(-1)[[0, 5]]] == [
        "before", "pick-cube"]
    assert "next.success" not in read_info(tmp_path / "ds")["features"]


def test_pretrain_and_export_the_belief(recording, tmp_path):
    _, dataset, _, _ = recording
    # craft pretrain with no data flags: observation.state is 7-d, each episode a context
    run = pretrain(tiny([dataset], tmp_path / "run", steps=4, checkpoint_every=4,
                        val_fraction=0.34, context_len=None))
    config = json.loads((run / "config.json").read_text())
    assert config["data"]["contexts"] == 3 and config["data"]["frames"] == 73
    belief = load_belief(run)
    assert belief.config.state_dim == 7
    out = tmp_path / "belief.mcap"
    result = invoke_craft("export-mcap", dataset, out, "--belief", run, "--episodes", "1,2")
    assert result.exit_code == 0, result.output
    messages = read_mcap(out)
    beliefs = messages["/craft/belief"]
    assert len(beliefs) == 45 == len(messages["/craft/state"])  # episodes 1 and 2: 25 + 20
    latent = belief.config.latent_dim
    mean = np.array([m["mean"] for _, m in beliefs])
    std = np.array([m["std"] for _, m in beliefs])
    assert mean.shape == std.shape == (45, latent) and (std > 0).all()
    # output 0 of a context is the prior; the rest is the model's own inference
    assert np.allclose(mean[[0, 25]], 0) and np.allclose(std[[0, 25]], 1)
    cols, _ = dataset_columns(dataset)
    first = np.flatnonzero(cols["episode_index"].reshape(-1) == 1)
    states = torch.as_tensor(cols["observation.state"][first][None])
    rewards = torch.as_tensor(cols["next.reward"].reshape(-1)[first][None])
    resets = torch.zeros(1, len(first), dtype=torch.bool)
    resets[0, 0] = True
    with torch.no_grad():
        mu, sigma = belief.infer(states, arrival_rewards(rewards, resets), resets)
    np.testing.assert_allclose(mean[:25], mu[0].numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(std[:25], sigma[0].numpy(), rtol=1e-6, atol=1e-6)
    assert [m["episode_index"] for _, m in messages["/craft/episode"]] == [1, 2]


def test_export_then_import_gives_back_the_dataset(small_collection, tmp_path):
    out = tmp_path / "all.mcap"
    result = invoke_craft("export-mcap", small_collection, out)
    assert result.exit_code == 0, result.output
    flags = result.stdout.split("NEW_DATASET ", 1)[1].split()
    with open(out, "rb") as f:
        (record,) = list(make_reader(f).iter_metadata())
    assert record.name == "craft_export" and record.metadata["import_flags"].split() == flags
    assert json.loads(record.metadata["config"])["dataset"] == str(small_collection)
    messages = read_mcap(out)
    assert set(messages) == {"/craft/state", "/craft/reward", "/craft/success",
                             "/craft/episode"}
    times = [t for t, _ in messages["/craft/state"]]
    assert times == sorted(times) and len(times) == 160
    assert times[1] - times[0] == PERIOD_NS  # frame timestamps, 80 fps
    assert times[40] - times[39] > 10**9  # episodes one after another, a pause between

    back = tmp_path / "back"
    result = invoke_craft("import-mcap", out, back, *flags)
    assert result.exit_code == 0, result.output
    keys = ("next.success", "next.done", "task_index")
    want, want_lengths = dataset_columns(small_collection, *keys)
    got, got_lengths = dataset_columns(back, *keys)
    assert got_lengths == want_lengths == [40] * 4
    assert got["observation.state"].dtype == np.float32
    for key in ("observation.state", "next.reward", "next.success", "next.done"):
        np.testing.assert_array_equal(got[key], want[key])  # exact, float32
    tasks_want, tasks_got = read_tasks(small_collection), read_tasks(back)
    assert ([tasks_got[int(i)] for i in got["task_index"].reshape(-1)]
            == [tasks_want[int(i)] for i in want["task_index"].reshape(-1)])

    # a subset, read back with the default gap split instead of the episode topic
    part = tmp_path / "part.mcap"
    assert invoke_craft("export-mcap", small_collection, part, "--episodes", "1,3").exit_code == 0
    result = invoke_craft("import-mcap", part, tmp_path / "gap", "--state-topic",
                          "/craft/state", "--state-field", "data", "--reward-topic",
                          "/craft/reward", "--reward-field", "value")
    assert result.exit_code == 0, result.output
    got, lengths = dataset_columns(tmp_path / "gap")
    rows = np.isin(want["episode_index"].reshape(-1), [1, 3])
    assert lengths == [40, 40]
    np.testing.assert_array_equal(got["observation.state"], want["observation.state"][rows])
    np.testing.assert_array_equal(got["next.reward"], want["next.reward"][rows])


def one_line_error(result) -> str:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def test_bad_input_is_one_line_and_writes_nothing(recording, tmp_path):
    folder, dataset, _, _ = recording
    log = folder / "a.mcap"
    out = tmp_path / "out"

    def run(*flags, files=(log,)):
        return one_line_error(invoke_craft("import-mcap", *files, out, *flags))

    def replace(flag, value):
        flags = list(FLAGS)
        flags[flags.index(flag) + 1] = value
        return flags

    error = run(*replace("--state-topic", "/robot/joint_states"))
    assert "no topic /robot/joint_states" in error
    assert "its topics are: /episode, /robot/reward, /robot/state, /robot/status" in error
    error = run(*replace("--state-field", "pose.orientation"))
    assert "no --state-field 'pose.orientation'" in error
    assert "header.seq, name (str), pose.position.x, pose.position.y" in error
    assert "joints (list of 4)" in error
    error = run(*replace("--state-field", "pose.position,name"))
    assert "'name' of /robot/state is not numeric" in error and '"arm"' in error
    error = run(*replace("--reward-field", "reward.value,reward.value"))
    assert "--reward-field must name one number" in error
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("a text file, not a recording\n")
    error = run(*FLAGS, files=(log, not_mcap))
    assert f"{not_mcap} is not a readable MCAP file" in error
    error = run(*FLAGS, "--fps", "1000")  # rewards 3 ms late: none within 0.5 ms
    assert "nothing to write: of 55 states, 55 had no reward within 0.5 ms" in error
    error = run(*FLAGS, "--episode-topic", "/robot/status", "--episode-gap-s", "2")
    assert "not both" in error
    assert not out.exists() and not list(tmp_path.glob(".*"))
    # an OUT that exists is refused, as is an export over an existing file
    error = one_line_error(invoke_craft("import-mcap", log, dataset, *FLAGS))
    assert "exists; choose another OUT" in error
    error = one_line_error(invoke_craft("export-mcap", dataset, log))
    assert "exists; choose another OUT" in error
    error = one_line_error(invoke_craft("export-mcap", dataset, tmp_path / "x.mcap",
                                        "--episodes", "1,9"))
    assert "has no episode 9; it has 3 episodes (0..2)" in error
    assert not (tmp_path / "x.mcap").exists() and not list(tmp_path.glob(".*"))
