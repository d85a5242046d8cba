"""DATASET arguments: a local directory or a hub repo id, resolved to a local LeRobot root.

A repo id is looked up where lerobot 0.6 looks, in its order: first its dataset home
``$HF_LEROBOT_HOME/{repo_id}`` (where ``lerobot-record`` and lerobot's dataset tools write,
and where a copy placed by hand is found), then its hub snapshot cache under
``$HF_LEROBOT_HOME/hub``. lerobot, without ``root``, fails under ``HF_HUB_OFFLINE=1`` even when
the snapshot is there, so we resolve the snapshot ourselves with
``huggingface_hub.snapshot_download`` on the same cache: online it downloads (or refreshes) the
copy; offline it returns the cached one without a network call.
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


def lerobot_home() -> Path:
    """lerobot's dataset home (read each call: tests and users set HF_LEROBOT_HOME)."""
    return Path(os.getenv("HF_LEROBOT_HOME", HF_LEROBOT_HOME)).expanduser()


def hub_cache_dir() -> Path:
    """Where lerobot keeps hub snapshots."""
    return lerobot_home() / "hub"


def resolve_dataset(name: str | Path, download_media: bool = False) -> Path:
    """The local root of DATASET ``name``: a directory as is, or a hub repo id's copy in
    ``$HF_LEROBOT_HOME/{repo_id}``, else its hub snapshot (downloaded when online).

    ``download_media`` False fetches no image or video files (CRAFT reads states and rewards).
    The error for a repo id found nowhere names every place looked at.
    """
    path = Path(name).expanduser()
    if path.exists():
        if not is_dataset_root(path):
            raise ValueError(f"{path} is not a LeRobot dataset (no meta/info.json)")
        return path
    name = str(name)
    if not REPO_ID.match(name):
        raise ValueError(f"{name} is neither a directory nor a hub repo id (owner/name)")
    home = lerobot_home() / name
    if is_dataset_root(home):
        return home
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
        errors.append(f"{revision}: a snapshot without meta/info.json")
    at_home = "no meta/info.json there" if home.exists() else "no such directory"
    raise ValueError(f"cannot open dataset {name}: looked at {path.absolute()} (no such "
                     f"directory), {home} ({at_home}) and the hub cache {hub_cache_dir()}, "
                     f"where the hub gave {'; '.join(errors)} (offline? place a copy in one "
                     "of these)")
