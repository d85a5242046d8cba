"""``craft info``: what a dataset holds, per task; or how far an interrupted collection got."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from craft_data.collection_store import collection_status
from craft_data.features import REWARD, SUCCESS
from craft_data.frames import read_columns, read_info, read_tasks
from craft_data.hub import resolve_dataset


def dataset_info(dataset: str | Path) -> dict:
    """Episodes, frames, fps, features and per-task episodes / success rate / mean return.

    An incomplete ``craft collect`` output gives ``{"complete": False, ...}`` with its progress
    and the command that resumes it, instead of reading half-written files.
    """
    root = resolve_dataset(dataset)
    status = collection_status(root)
    if status is not None and not status.complete:
        return {
            "complete": False, "path": str(root),
            "meta_episodes_committed": status.committed, "meta_episodes_staged": status.staged,
            "meta_episodes_total": status.total,
            "resume": f"craft collect {root} {status.settings['collect_flags']} --resume"
                      + (" --backend ray" if status.backend == "ray" else ""),
        }
    info = read_info(root)
    features = info["features"]
    wanted = ["episode_index", "task_index", REWARD]
    has_success = SUCCESS in features
    if has_success:
        wanted.append(SUCCESS)
    cols = read_columns(root, wanted)
    tasks = read_tasks(root)
    episodes, first = np.unique(cols["episode_index"], return_index=True)
    inverse = np.searchsorted(episodes, cols["episode_index"])
    returns = np.bincount(inverse, weights=cols[REWARD].reshape(-1), minlength=len(episodes))
    episode_task = cols["task_index"].reshape(-1)[first]
    if has_success:
        succeeded = np.bincount(inverse, weights=cols[SUCCESS].reshape(-1).astype(float),
                                minlength=len(episodes)) > 0
    per_task = {}
    for task_index in np.unique(episode_task):
        mask = episode_task == task_index
        per_task[tasks.get(int(task_index), str(task_index))] = {
            "episodes": int(mask.sum()),
            "success_rate": float(succeeded[mask].mean()) if has_success else None,
            "mean_return": float(returns[mask].mean()),
        }
    return {
        "complete": True, "path": str(root),
        "episodes": int(info["total_episodes"]), "frames": int(info["total_frames"]),
        "fps": info["fps"],
        "features": {k: {"dtype": v["dtype"], "shape": list(v["shape"])}
                     for k, v in features.items()},
        "tasks": per_task,
    }
