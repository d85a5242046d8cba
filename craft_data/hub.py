"""DATASET arguments: a local directory or a hub repo id, resolved to a local LeRobot root.

lerobot 0.6 keeps hub downloads in a snapshot cache under ``$HF_LEROBOT_HOME/hub`` and, without
``root``, fails under ``HF_HUB_OFFLINE=1`` even when the snapshot is there (NOTES.md, section 3).
We resolve the snapshot ourselves with ``huggingface_hub.snapshot_download`` on the same cache:
online it downloads (or refreshes) the copy; offline it returns the cached one without a network
call.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from huggingface_hub import snapshot_download
from huggingface_hub.errors import LocalEntryNotFoundError
from lerobot.datasets.dataset_metadata import CODEBASE_VERSION
from lerobot.utils.constants import HF_LEROBOT_HOME

REPO_ID = re.compile(r"^[\w.-]+/[\w.-]+$")


def is_dataset_root(path: Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


def hub_cache_dir() -> Path:
    """Where lerobot keeps hub snapshots (read each call: tests and users set HF_LEROBOT_HOME)."""
    return Path(os.getenv("HF_LEROBOT_HOME", HF_LEROBOT_HOME)).expanduser() / "hub"


def resolve_dataset(name: str | Path, download_media: bool = False) -> Path:
    """The local root of DATASET ``name``: a directory as is, or a hub repo id's snapshot.

    ``download_media`` False fetches no image or video files (CRAFT reads states and rewards).
    """
    path = Path(name).expanduser()
    if path.exists():
        if not is_dataset_root(path):
            raise ValueError(f"{path} is not a LeRobot dataset (no meta/info.json)")
        return path
    name = str(name)
    if not REPO_ID.match(name):
        raise ValueError(f"{name} is neither a directory nor a hub repo id (owner/name)")
    ignore = None if download_media else ["videos/*", "images/*"]
    errors = []
    for revision in (CODEBASE_VERSION, "main"):
        try:
            root = Path(snapshot_download(name, repo_type="dataset", revision=revision,
                                          cache_dir=hub_cache_dir(), ignore_patterns=ignore))
        except LocalEntryNotFoundError as e:
            errors.append(f"{revision}: {e.__class__.__name__}")
            continue
        except Exception as e:  # noqa: BLE001 - the hub's many error types, reported in one line
            errors.append(f"{revision}: {e.__class__.__name__}: {str(e).splitlines()[0]}")
            continue
        if is_dataset_root(root):
            return root
    raise ValueError(f"cannot open dataset {name}: not found locally, and the hub gave "
                     f"{'; '.join(errors)} (offline? a copy must be in {hub_cache_dir()})")
