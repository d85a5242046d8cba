"""Writing and reading LeRobot v3.0 datasets with lerobot's own code.

What we do differently from lerobot's defaults (the video backend we name, the fast writer of
state-only datasets, the silenced logs), with the lerobot versions each was written for, lives
in :mod:`craft_data.lerobot_compat`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

# VIDEO_BACKEND, silence_lerobot_logging and RELABEL_COLUMNS are re-exported (``as``): the
# pipelines and tests import them from here.
from craft_data.features import (
    ACTION,
    ACTION_NOISE,
    DONE,
    EPISODE_IN_META,
    META_EPISODE_INDEX,
    OBS_GOAL,
    OBS_GOAL_RELABEL,
    OBS_STATE,
    REWARD,
    REWARD_RELABEL,
    SUCCESS,
    VARIATION_INDEX,
    VARIATION_INDEX_RELABEL,
)
from craft_data.features import RELABEL_COLUMNS as RELABEL_COLUMNS
from craft_data.lerobot_compat import VIDEO_BACKEND as VIDEO_BACKEND
from craft_data.lerobot_compat import fast_state_only_writes, video_backend
from craft_data.lerobot_compat import silence_lerobot_logging as silence_lerobot_logging

FPS = 80
ROBOT_TYPE = "sawyer"

# Per-frame bookkeeping columns that describe where a frame sits in the collection.
INDEX_COLUMNS = {
    VARIATION_INDEX: ("int64", "index of the task variation (0..49 within its task)"),
    META_EPISODE_INDEX: ("int64", "index of the meta-episode in the dataset (unique)"),
    EPISODE_IN_META: ("int64", "position of the episode inside its meta-episode"),
}


def _feature(dtype: str, shape: tuple[int, ...], names: list[str] | None = None) -> dict:
    return {"dtype": dtype, "shape": shape, "names": names}


def collection_features(state_dim: int, action_dim: int, record_actions: bool,
                        noise_column: bool = True, relabel: int = 0) -> dict:
    """The LeRobot feature spec of a ``craft collect`` dataset (``noise_column`` False: a
    learner's experience, whose actions are sampled, not noised; ``relabel`` K > 0: the
    :data:`RELABEL_COLUMNS`, K of each a frame)."""
    features = {
        OBS_STATE: _feature("float32", (state_dim,)),
        # Privileged: where the hidden goal was. For probes and analysis, never a model input.
        OBS_GOAL: _feature("float32", (3,), ["x", "y", "z"]),
    }
    if record_actions:
        features[ACTION] = _feature("float32", (action_dim,))
    features |= {
        REWARD: _feature("float32", (1,)),
        DONE: _feature("bool", (1,)),
        SUCCESS: _feature("bool", (1,)),
    }
    for name, (dtype, _doc) in INDEX_COLUMNS.items():
        features[name] = _feature(dtype, (1,))
    if noise_column:
        features[ACTION_NOISE] = _feature("float32", (1,))
    if relabel:
        features |= {
            REWARD_RELABEL: _feature("float32", (relabel,)),
            # flat (x0, y0, z0, x1, ...): lerobot's aggregate_datasets (--backend ray's merge)
            # cannot convert a 2-D (K, 3) feature
            OBS_GOAL_RELABEL: _feature(
                "float32", (3 * relabel,), [f"{axis}{k}" for k in range(relabel)
                                            for axis in "xyz"]),
            VARIATION_INDEX_RELABEL: _feature("int64", (relabel,)),
        }
    return features


def recording_features(state_names: list[str], with_success: bool) -> dict:
    """The LeRobot feature spec of an imported recording (``craft import-mcap``): action-free,
    no goal or meta-episode columns; the state's dimensions named after its source fields."""
    features = {
        OBS_STATE: _feature("float32", (len(state_names),), list(state_names)),
        REWARD: _feature("float32", (1,)),
        DONE: _feature("bool", (1,)),
    }
    if with_success:
        features[SUCCESS] = _feature("bool", (1,))
    return features


def create_dataset(root: Path, repo_id: str, features: dict, fps: int = FPS,
                   robot_type: str | None = ROBOT_TYPE) -> LeRobotDataset:
    """A new empty dataset (``fps`` and ``robot_type``: MetaWorld's unless a recording's)."""
    return LeRobotDataset.create(
        repo_id, fps=fps, features=features, root=root, robot_type=robot_type,
        use_videos=False, video_backend=video_backend(),
    )


def resume_dataset(root: Path, repo_id: str) -> LeRobotDataset:
    return LeRobotDataset.resume(repo_id, root=root, video_backend=video_backend())


def open_dataset(root: Path, repo_id: str | None = None) -> LeRobotDataset:
    """lerobot's reader on a local copy (no network)."""
    return LeRobotDataset(repo_id or f"local/{Path(root).name}", root=root,
                          video_backend=video_backend())


def save_episode_arrays(
    dataset: LeRobotDataset, task: str, columns: dict[str, np.ndarray]
) -> None:
    """Append one episode given as whole columns (one row per frame) through ``save_episode``.

    ``columns`` holds every feature of the dataset; lerobot fills in the index columns.
    """
    n = len(columns[REWARD])
    buffer: dict = {
        "size": n,
        "task": [task] * n,
        "episode_index": dataset.meta.total_episodes,
        "index": np.arange(n),  # placeholders: lerobot overwrites both
        "task_index": np.zeros(n, np.int64),
        "frame_index": np.arange(n),
        "timestamp": np.arange(n) / dataset.fps,  # float64, as add_frame gives it (stats)
    }
    for key, ft in dataset.meta.features.items():
        if key in buffer:
            continue
        values = np.asarray(columns[key])
        buffer[key] = values.reshape(n, *ft["shape"]).astype(ft["dtype"], copy=False)
    with fast_state_only_writes(dataset):
        dataset.save_episode(episode_data=buffer)
