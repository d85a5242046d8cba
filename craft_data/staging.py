"""Finished meta-episodes waiting to be written: one ``.npz`` each, never half there.

Kept free of lerobot so that collection workers import only numpy and MetaWorld.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

STATE_DIR = ".craft"


def staging_dir(root: Path) -> Path:
    return Path(root) / STATE_DIR / "staging"


def staging_path(root: Path, index: int) -> Path:
    return staging_dir(root) / f"me-{index:06d}.npz"


def staged_indices(root: Path) -> list[int]:
    directory = staging_dir(root)
    if not directory.exists():
        return []
    return sorted(
        int(p.name[3:9]) for p in directory.glob("me-[0-9]*.npz") if ".tmp" not in p.name
    )


def stage_meta_episode(root: Path, index: int, arrays: dict[str, np.ndarray]) -> None:
    """Write, then rename: a reader sees the whole file or none of it."""
    path = staging_path(root, index)
    # Unique per process: a worker orphaned by a killed collection may still be finishing the
    # same meta-episode as a worker of the resumed one (same content, harmless rename).
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def load_staged(root: Path, index: int) -> dict[str, np.ndarray]:
    with np.load(staging_path(root, index)) as f:
        return {k: f[k] for k in f.files}
