"""Training contexts: our collections and foreign LeRobot schemas, read with pyarrow."""

from __future__ import annotations

import numpy as np
import pytest

from craft_data.contexts import Normalization, load_contexts, sample_windows
from craft_data.lerobot_io import create_dataset


def foreign_dataset(root, episodes=3, n=12, with_nan_in=None, images=True):
    """A dataset shaped like lerobot/metaworld_mt50: the 39-d state is
    observation.environment_state, observation.state is 4-d, images stored, no next.done,
    no meta-episode columns. Written with lerobot's own frame-by-frame writer."""
    features = {
        "observation.environment_state": {"dtype": "float32", "shape": (39,), "names": None},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if images:
        features["observation.image"] = {"dtype": "image", "shape": (16, 16, 3),
                                         "names": ["height", "width", "channels"]}
    ds = create_dataset(root, "someone/foreign", features)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        for t in range(n):
            env_state = rng.standard_normal(39).astype(np.float32)
            if with_nan_in == e and t == 5:
                env_state[2] = np.nan
            frame = {"task": f"task-{e % 2}", "observation.environment_state": env_state,
                     "observation.state": env_state[:4],
                     "action": rng.uniform(-1, 1, 4).astype(np.float32),
                     "next.reward": np.array([t / n], np.float32),
                     "next.success": np.array([t == n - 1])}
            if images:
                frame["observation.image"] = rng.integers(0, 255, (16, 16, 3), dtype=np.uint8)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root


def test_collection_contexts_are_meta_episodes(small_collection):
    data = load_contexts([small_collection], with_goals=True)
    # 2 tasks x 1 variation x 1 meta-episode of 2 episodes x 40 steps
    assert data.num_contexts == 2 and list(data.context_lengths) == [80, 80]
    assert data.state_dim == 39 and data.states.dtype == np.float32
    assert sorted(data.context_tasks) == ["push-v3", "reach-v3"]
    assert list(np.flatnonzero(data.resets)) == [0, 40, 80, 120]
    assert list(np.flatnonzero(data.episode_last)) == [39, 79, 119, 159]
    assert data.goals is not None and np.isfinite(data.goals).all()
    assert data.actions is None


def test_foreign_schema_with_images(tmp_path):
    root = foreign_dataset(tmp_path / "foreign")
    with pytest.raises(ValueError, match="observation.environment_state"):
        # the error lists the columns there are
        load_contexts([root], state_key="observation.missing")
    data = load_contexts([root], state_key="observation.environment_state", with_actions=True)
    assert data.state_dim == 39 and data.action_dim == 4
    assert data.num_contexts == 3  # no meta-episode columns: each episode its own context
    assert list(np.flatnonzero(data.resets)) == [0, 12, 24]  # from episode_index
    # no variation column: each context is its own validation group
    assert len(np.unique(data.context_groups)) == 3
    train, val = data.split_by_group(0.34, seed=0)
    assert len(val) == 1 and len(train) == 2


def test_nan_names_the_episode(tmp_path):
    root = foreign_dataset(tmp_path / "nan", with_nan_in=1, images=False)
    with pytest.raises(ValueError, match="episode 1"):
        load_contexts([root], state_key="observation.environment_state")


def test_missing_actions_for_a_model_that_needs_them(small_collection, tmp_path):
    from pipelines.collect import CollectConfig, collect

    out = tmp_path / "no-actions"
    collect(CollectConfig(out=out, benchmark="reach-v3", split="train", variations=1,
                          episodes_per_meta=1, max_steps=10, workers=1, record_actions=False),
            show_progress=False)
    with pytest.raises(ValueError, match="no 'action' column"):
        load_contexts([out], with_actions=True)
    assert load_contexts([small_collection], with_actions=True).action_dim == 4


def test_several_datasets_mix(small_collection, tmp_path):
    root = foreign_dataset(tmp_path / "f", images=False)
    with pytest.raises(ValueError, match="sizes differ"):
        load_contexts([small_collection, root])  # 39-d against the 4-d observation.state
    data = load_contexts([small_collection, small_collection])
    assert data.num_contexts == 4 and len(data.states) == 320
    assert len(np.unique(data.context_groups)) == 4  # the copies' variations stay apart


def test_validation_holds_out_whole_variations(tmp_path):
    from pipelines.collect import CollectConfig, collect

    out = tmp_path / "vars"
    collect(CollectConfig(out=out, benchmark="reach-v3", split="train", variations=5,
                          meta_episodes=2, episodes_per_meta=1, max_steps=8, workers=1),
            show_progress=False)
    data = load_contexts([out])
    assert data.num_contexts == 10 and len(np.unique(data.context_groups)) == 5
    train, val = data.split_by_group(0.2, seed=1)
    assert len(val) == 2  # one variation = its two meta-episodes
    assert not set(data.context_groups[train]) & set(data.context_groups[val])


def test_windows_and_masks(small_collection):
    data = load_contexts([small_collection])
    rng = np.random.default_rng(0)
    batch = sample_windows(data, np.arange(data.num_contexts), 6, 50, rng)
    assert batch.states.shape == (6, 50, 39) and batch.valid.all()
    assert batch.resets[:, 0].all()
    # no target at the last frame of a window or of an episode
    assert not batch.target_mask[:, -1].any()
    long = sample_windows(data, np.arange(data.num_contexts), 3, 100, rng)
    assert long.valid[:, :80].all() and not long.valid[:, 80:].any()  # 80-frame contexts padded
    assert not long.target_mask[:, 39].any() and long.target_mask[:, 40].all()
    assert np.all(long.next_rewards[~long.valid] == 0)


def test_weighted_windows_come_only_from_weighted_contexts(reach4):
    data = load_contexts([reach4])
    assert data.context_sources.tolist() == [0, 0, 0, 0]
    rng = np.random.default_rng(0)
    whole = data.max_context_len
    only_last = sample_windows(data, np.arange(4), 8, whole, rng,
                               weights=np.array([0, 0, 0, 1.0]))
    last = data.context_starts[3] + np.arange(whole)
    assert np.array_equal(only_last.states, np.broadcast_to(data.states[last], (8, whole, 39)))
    # half and half between the first and the last: both appear, the others never
    windows = sample_windows(data, np.arange(4), 64, whole, rng,
                             weights=np.array([0.5, 0, 0, 0.5])).states
    contexts = [data.states[data.context_starts[c] + np.arange(whole)] for c in range(4)]
    seen = [c for w in windows for c in range(4) if np.array_equal(w, contexts[c])]
    assert len(seen) == 64 and set(seen) == {0, 3}


def test_normalization_ignores_constant_dims(small_collection):
    data = load_contexts([small_collection])
    norm = Normalization.of(data, np.arange(data.num_contexts))
    assert np.all(norm.state_std[36:39] == 1.0)  # the zeroed goal
    assert norm.state_mean.shape == (39,) and norm.reward_std > 0
