"""Reward relabelling: craft collect --relabel K and craft pretrain --relabel.

The relabelled reward must be the reward a real rollout on the other variation earns, the real
frames must not change, no relabel may carry a test (or the frame's own) variation, and
pretraining must take the relabelled views without letting a held-out goal into training.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from conftest import craft_killed_when, invoke_craft, tiny_sizes
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from test_resume import dataset_contents

from craft_data.benchmarks import load_benchmark
from craft_data.contexts import load_contexts, sample_windows
from craft_data.frames import data_files, read_columns, read_info
from craft_data.lerobot_io import RELABEL_COLUMNS
from craft_model import build_belief, save_belief
from pipelines.collect import CollectConfig, collect
from pipelines.pretrain import (
    RECIPE_GOAL_WEIGHT,
    PretrainConfig,
    prepare_data,
    pretrain,
    resolve_data_defaults,
)

# 3 variations of reach-v3, 2 relabels each: every other variation of the task
REACH = dict(benchmark="reach-v3", split="train", variations=3, meta_episodes=1,
             episodes_per_meta=2, max_steps=40, noise=(0.1,), seed=0)
TINY = {"d_model": 16, "n_heads": 2, "ffn_dim": 32}


def read_all(root) -> pa.Table:
    return pa.concat_tables(pq.read_table(f) for f in data_files(root))


@pytest.fixture(scope="module")
def relabelled(tmp_path_factory):
    out = tmp_path_factory.mktemp("relabel") / "reach"
    # a commit after each meta-episode, as the killed collection below makes them
    collect(CollectConfig(out=out, workers=1, relabel=2, commit_every_frames=80, **REACH),
            show_progress=False)
    return out


def test_relabelled_reward_is_what_a_real_rollout_on_that_variation_earns(relabelled):
    """reach-v3's reward reads only the hand and the goal: driving a real env set to variation
    B with the recorded actions must reproduce the hand's states and earn the relabel's reward."""
    cols = read_columns(relabelled, ["observation.state", "action", "next.reward",
                                     "meta_episode_index", *RELABEL_COLUMNS])
    variations = load_benchmark("reach-v3", "train", 3, 0)[0].variations
    env = ALL_V3_ENVIRONMENTS["reach-v3"]()
    frames = np.flatnonzero(cols["meta_episode_index"] == 0)  # variation 0, 2 episodes of 40
    for j, b in enumerate(cols["variation_index_relabel"][frames[0]]):
        env.set_task(variations[b])
        rewards, states = [], []
        for episode in range(2):
            obs, _ = env.reset()
            for t in frames[episode * 40:(episode + 1) * 40]:
                states.append(obs)
                obs, reward, *_ = env.step(cols["action"][t])
                rewards.append(reward)
            assert np.allclose(env._target_pos, cols["observation.goal_relabel"][frames[0]]
                               .reshape(2, 3)[j])
        states = np.array(states, np.float32)
        # the same hand, gripper and previous hand: the same trajectory, on B's goal
        for dims in (slice(0, 4), slice(18, 22)):
            np.testing.assert_allclose(states[:, dims], cols["observation.state"][frames, dims],
                                       atol=1e-6)
        np.testing.assert_allclose(cols["next.reward_relabel"][frames, j], rewards, rtol=1e-5,
                                   atol=1e-5)
        # and it is another reward: B's goal is elsewhere
        assert np.abs(cols["next.reward_relabel"][frames, j]
                      - cols["next.reward"][frames]).max() > 0.1


def test_relabelling_leaves_the_real_frames_alone(relabelled, tmp_path):
    plain = tmp_path / "plain"
    collect(CollectConfig(out=plain, workers=1, **REACH), show_progress=False)
    names = pq.read_schema(data_files(plain)[0]).names
    assert not set(RELABEL_COLUMNS) & set(names)  # --relabel 0: today's columns
    assert not set(RELABEL_COLUMNS) & set(read_info(plain)["features"])
    # the same frames, relabels or not: the relabelling never disturbs the real steps
    assert read_all(relabelled).select(names).equals(read_all(plain))
    settings = json.loads((relabelled / "meta" / "craft_collection.json").read_text())
    assert settings["relabel"] == 2 and "--relabel 2" in settings["collect_flags"]
    info = read_info(relabelled)["features"]
    assert info["next.reward_relabel"]["shape"] == [2]
    assert info["observation.goal_relabel"]["shape"] == [6]  # (x, y, z) of each relabel
    assert info["observation.goal_relabel"]["names"][3:] == ["x1", "y1", "z1"]
    assert info["variation_index_relabel"]["dtype"] == "int64"


def test_relabels_are_other_variations_of_the_task_and_split(tmp_path):
    """ML1 --split all: the train variations relabel with train variations only (0..2), the
    test variations (50..52) with test ones only; never the frame's own variation."""
    out = tmp_path / "all"
    collect(CollectConfig(out=out, benchmark="reach-v3,push-v3", split="all", variations=3,
                          meta_episodes=2, episodes_per_meta=1, max_steps=4, relabel=2,
                          workers=2), show_progress=False)
    cols = read_columns(out, ["task_index", "variation_index", "meta_episode_index",
                              "observation.goal", *RELABEL_COLUMNS])
    relabel = cols["variation_index_relabel"]
    own = cols["variation_index"].reshape(-1, 1)
    assert not (relabel == own).any()
    assert np.all((relabel < 50) == (own < 50))  # a train frame never sees a test goal
    assert np.all(np.sort(relabel, axis=1)[:, 0] != np.sort(relabel, axis=1)[:, 1])
    goal_of = {(t, v): g for t, v, g in zip(cols["task_index"], cols["variation_index"],
                                            cols["observation.goal"], strict=True)}
    goals = cols["observation.goal_relabel"].reshape(-1, 2, 3)
    for i in range(len(relabel)):
        for j in range(2):  # the goal a relabel carries is that variation's own goal
            assert np.array_equal(goals[i, j], goal_of[(cols["task_index"][i], relabel[i, j])])
    # a meta-episode keeps its relabels: a context is one task throughout
    for m in np.unique(cols["meta_episode_index"]):
        rows = relabel[cols["meta_episode_index"] == m]
        assert (rows == rows[0]).all()
    # deterministic from the seed, whatever the worker count
    again = tmp_path / "again"
    collect(CollectConfig(out=again, benchmark="reach-v3,push-v3", split="all", variations=3,
                          meta_episodes=2, episodes_per_meta=1, max_steps=4, relabel=2,
                          workers=1), show_progress=False)
    assert read_all(out).equals(read_all(again))


def test_too_many_relabels_is_one_line_nothing_written(tmp_path):
    out = tmp_path / "out"
    result = invoke_craft("collect", out, "--benchmark", "reach-v3", "--variations", "2",
                          "--relabel", "2")
    assert result.exit_code == 2 and "--relabel must be in 0..1" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not out.exists()


def test_a_killed_relabelled_collection_resumes_to_the_uninterrupted_one(relabelled, tmp_path):
    flags = ["--benchmark", "reach-v3", "--split", "train", "--variations", "3",
             "--episodes-per-meta", "2", "--max-steps", "40", "--noise", "0.1", "--seed", "0",
             "--relabel", "2", "--commit-every", "80", "--workers", "1", "--quiet"]
    out = tmp_path / "ds"
    # killed past the first meta-episode's commit, before the last
    with craft_killed_when(["collect", out, *flags], out, lambda o: any(
            (o / ".craft" / "commits").glob("00000[12]/manifest.json"))):
        resumed = invoke_craft("collect", out, *flags, "--resume")
        assert resumed.exit_code == 0, resumed.output
    assert not (out / ".craft").exists()
    assert dataset_contents(out) == dataset_contents(relabelled)


def test_views_share_the_states_and_take_the_relabelled_rewards(relabelled):
    data = load_contexts([relabelled], with_goals=True, with_relabels=True)
    assert len(data.states) == 240  # stored once, not 1 + K times
    assert data.relabel_rewards.shape == (240, 2) and data.relabel_goals.shape == (240, 2, 3)
    cols = read_columns(relabelled, ["next.reward_relabel", "variation_index_relabel"])
    np.testing.assert_array_equal(data.relabel_rewards, cols["next.reward_relabel"])
    # the group of a view's goal is the group of that variation's own context
    for c in range(3):
        for j in range(2):
            v = cols["variation_index_relabel"][data.context_starts[c], j]
            assert data.relabel_groups[c, j] == data.context_groups[v]

    contexts, views = data.views(np.arange(3))
    assert len(contexts) == 9 and sorted(views) == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    # one (context, view) pair: its window carries that view's rewards, the context's states
    for c, view in ((1, 0), (1, 2), (2, 1)):
        batch = sample_windows(data, np.array([c]), 2, 80, np.random.default_rng(0),
                               views=np.array([view]))  # whole 80-frame contexts
        frames = slice(data.context_starts[c], data.context_starts[c] + 80)
        expected = data.next_rewards if view == 0 else data.relabel_rewards[:, view - 1]
        np.testing.assert_array_equal(batch.states[0], data.states[frames])
        np.testing.assert_array_equal(batch.next_rewards[0], expected[frames])
        # and that view's goal: a goal-supervised belief decodes the task of the rewards
        goal = data.goals if view == 0 else data.relabel_goals[:, view - 1]
        np.testing.assert_array_equal(batch.goals[0], goal[frames])
        assert view == 0 or not np.allclose(batch.goals[0], data.goals[frames])
    # views all 0: the windows of sampling without views, draw for draw
    a = sample_windows(data, np.arange(3), 5, 30, np.random.default_rng(1))
    b = sample_windows(data, np.arange(3), 5, 30, np.random.default_rng(1),
                       views=np.zeros(3, np.int64))
    assert np.array_equal(a.states, b.states) and np.array_equal(a.next_rewards, b.next_rewards)
    # select (probes on the held-out contexts) keeps each context's relabels
    part = data.select(np.array([2]))
    np.testing.assert_array_equal(part.relabel_rewards, data.relabel_rewards[160:])
    np.testing.assert_array_equal(part.relabel_groups, data.relabel_groups[[2]])


def test_a_held_out_variations_goal_stays_out_of_training(relabelled, tmp_path):
    config = PretrainConfig(datasets=[str(relabelled)], out=tmp_path / "run", relabel=True,
                            val_fraction=0.34, seed=0, context_len=40, device="cpu",
                            show_progress=False)
    prepared = prepare_data(config)
    data = prepared.data
    (val_group,) = np.unique(data.context_groups[prepared.val])
    contexts, views = prepared.train_views
    assert set(contexts) == set(prepared.train)  # no view of a held-out context
    for c, view in zip(contexts, views, strict=True):
        if view:
            assert data.relabel_groups[c, view - 1] != val_group
    # 2 training contexts x (own + 2 relabels), less the 2 views carrying the held-out goal
    assert len(views) == 4
    # the statistics are the training contexts' own rewards', on the scale the model reads
    # them on: the goal recipe's symlog, or the paper's linear one
    rewards = data.next_rewards[data.frame_indices(prepared.train)].astype(np.float64)
    squashed = np.log1p(rewards)  # rewards >= 0
    assert prepared.norm.reward_mean == pytest.approx(float(squashed.mean()))
    assert prepared.norm.reward_std == pytest.approx(float(squashed.std()))
    config.model = {"reward_scale": "linear"}
    assert prepare_data(config).norm.reward_mean == pytest.approx(float(rewards.mean()))
    assert prepare_data(config).norm.reward_std == pytest.approx(float(rewards.std()))


def test_pretrain_relabel_runs_records_and_refuses(relabelled, tmp_path):
    def tiny(out, **kw) -> PretrainConfig:
        return PretrainConfig(datasets=[str(relabelled)], out=out, **{
            **dict(steps=4, batch_size=2, context_len=40, log_every=2, checkpoint_every=2,
                   val_fraction=0.34, model=TINY, show_progress=False, device="cpu",
                   relabel=True), **kw})

    run = pretrain(tiny(tmp_path / "run"))
    config = json.loads((run / "config.json").read_text())
    assert config["relabel"] is True and config["data"]["train_views"] == 4
    with pytest.raises(ValueError, match="relabel True \\(asked False\\)"):
        pretrain(tiny(run, relabel=False, resume=True, steps=6))
    # goal supervision trains on the relabelled views too (which goal each view carries is
    # the windows test's above): every update's goal loss is a number, not NaN
    supervised = pretrain(tiny(tmp_path / "goal", goal_weight=5.0))
    lines = [json.loads(x) for x in (supervised / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(x["goal_mse"]) for x in lines if "loss" in x)
    plain = tmp_path / "plain"
    collect(CollectConfig(out=plain, benchmark="reach-v3", split="train", variations=2,
                          episodes_per_meta=1, max_steps=10, workers=1), show_progress=False)
    result = invoke_craft("pretrain", plain, "--out", tmp_path / "refused", "--relabel",
                          "--device", "cpu")
    assert result.exit_code == 2 and "no relabelled rewards" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr


def test_the_recipe_takes_relabels_and_the_goal_where_every_dataset_has_them(relabelled,
                                                                             tmp_path):
    """Left to the recipe, --relabel and --goal-weight follow the data; a resumed run keeps
    what it was trained with, whatever its data would give now."""
    plain = tmp_path / "plain"
    collect(CollectConfig(out=plain, benchmark="reach-v3", split="train", variations=2,
                          episodes_per_meta=1, max_steps=4, workers=1), show_progress=False)

    def resolved(datasets, **kw) -> tuple:
        config = PretrainConfig(datasets=[str(d) for d in datasets], out=tmp_path / "x", **kw)
        resolve_data_defaults(config)
        return config.relabel, config.goal_weight

    assert resolved([relabelled]) == (True, RECIPE_GOAL_WEIGHT)
    assert resolved([relabelled, plain]) == (False, 0.0)  # one dataset without relabels
    assert resolved([plain]) == (False, 0.0)
    assert resolved([relabelled], recipe="paper") == (False, 0.0)
    assert resolved([relabelled], goal_weight=2.0) == (True, 2.0)
    assert resolved([relabelled], relabel=False) == (False, 0.0)
    assert resolved([relabelled], model={"beta_goal": 3.0}) == (True, 0.0)
    assert resolved([relabelled], reward_key="observation.reward") == (False, 0.0)

    def tiny_pretrain(out, steps: int, *extra):
        return invoke_craft("pretrain", relabelled, "--out", out, "--steps", steps,
                            "--batch-size", 2, "--context-len", 40, "--checkpoint-every", 2,
                            "--val-fraction", 0.34, "--device", "cpu", "--quiet", *extra,
                            *[x for k, v in TINY.items() for x in ("--model", f"{k}={v}")])

    run = tmp_path / "run"
    result = tiny_pretrain(run, 2)
    assert result.exit_code == 0, result.output
    assert "relabelled views on, goal weight 10" in result.stdout
    config = json.loads((run / "config.json").read_text())
    assert config["relabel"] is True and config["goal_weight"] == RECIPE_GOAL_WEIGHT
    assert config["data"]["train_views"] == 4 and config["model_config"]["beta_goal"] == 10
    # trained without them: resumed with the defaults, it goes on without them
    off = tmp_path / "off"
    first = tiny_pretrain(off, 2, "--no-relabel")
    assert first.exit_code == 0, first.output
    resumed = tiny_pretrain(off, 4, "--resume")
    assert resumed.exit_code == 0, resumed.output
    assert "relabelled views off, goal weight 0" in resumed.stdout
    assert json.loads((off / "config.json").read_text())["relabel"] is False


def test_datasets_with_other_relabel_counts_mix(relabelled, tmp_path):
    """K = 1 (lerobot stores a (1,) column as a scalar) beside K = 2: padded, never a view."""
    one = tmp_path / "one"
    collect(CollectConfig(out=one, benchmark="reach-v3", split="train", variations=2,
                          episodes_per_meta=1, max_steps=10, relabel=1, workers=1),
            show_progress=False)
    data = load_contexts([relabelled, one], with_goals=True, with_relabels=True)
    assert data.relabel_rewards.shape == (260, 2)
    assert np.isfinite(data.relabel_rewards[240:, 0]).all()
    assert np.isnan(data.relabel_rewards[240:, 1]).all()
    assert list(data.relabel_groups[3:, 1]) == [-1, -1]
    # the second dataset's variations 0 and 1 relabel each other, in its own groups
    assert list(data.relabel_groups[3:, 0]) == list(data.context_groups[[4, 3]])
    contexts, views = data.views(np.arange(5))
    assert len(views) == 3 * 3 + 2 * 2


def test_push_rewards_say_nothing_of_the_goal_until_the_hand_is_at_the_puck(tmp_path):
    """push-v3's reward reads the goal only through in_place, which it adds once the open
    gripper is within 2 cm of the puck: before that every relabelled reward equals the real
    one, and craft probe's ideal reward reader is blind (its guess the mean goal, R^2 0);
    after it, the rewards tell the 3 candidate goals apart, across the reset too."""
    out = tmp_path / "push"
    collect(CollectConfig(out=out, workers=1, relabel=2, benchmark="push-v3", split="train",
                          variations=3, meta_episodes=1, episodes_per_meta=2, max_steps=40,
                          noise=(0.0,), seed=0), show_progress=False)
    cols = read_columns(out, ["observation.state", "next.reward", "next.reward_relabel"])
    obs = cols["observation.state"]
    hand, puck = obs[:, :3], obs[:, 4:7]
    # the tcp sits between the pads, a little below the hand: 2 cm of tcp is > 2 cm of hand
    far = np.linalg.norm(hand - puck, axis=1) > 0.1
    assert far.sum() > 40
    equal = np.abs(cols["next.reward_relabel"] - cols["next.reward"][:, None]).max(1) < 1e-6
    assert equal[far].all()
    run = tmp_path / "run"
    torch.manual_seed(0)
    save_belief(build_belief("gru", state_dim=39, action_dim=4, **tiny_sizes("gru")),
                run / "checkpoints" / "last")
    result = invoke_craft("probe", run, out, "--positions", "5,39,40,41", "--json")
    assert result.exit_code == 0, result.output
    figures = json.loads(result.stdout)
    assert figures["goal_blind"]["5"] == 1.0
    assert figures["goal_r2_ideal"]["5"] == pytest.approx(0.0, abs=1e-9)
    for p in ("39", "40", "41"):  # p = 40 is episode 2's first frame: episode 1's rewards
        assert figures["goal_blind"][p] == 0.0
        assert figures["goal_r2_ideal"][p] == pytest.approx(1.0)
