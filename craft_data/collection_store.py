"""A LeRobot dataset written meta-episode by meta-episode that survives kill -9.

Layout of a collection in progress, beside lerobot's own ``meta/`` and ``data/``::

    OUT/meta/craft_collection.json   the settings (stays with the finished dataset: provenance)
    OUT/.craft/staging/me-000012.npz  finished meta-episodes not yet in the dataset
    OUT/.craft/commits/000008/        the last durable state: meta-episodes 0..7 are in the
                                      dataset; lerobot's rewritten-in-place meta files and the
                                      size of every file at that moment

Workers put each finished meta-episode in ``staging`` (write, then rename: never half there).
The writer appends them to the dataset in canonical order and, every ``commit_every_frames``
frames, finalizes the dataset (lerobot writes the parquet footers) and records a commit. After a
kill, :meth:`CollectionStore.recover` rolls the dataset back to its last commit (files written
after it are deleted, lerobot's info/stats/tasks restored) and keeps the staged meta-episodes,
so no finished meta-episode is lost or written twice. Commit points depend only on frame
counts, so a resumed collection's files equal an uninterrupted one's. ``.craft/`` is removed
once the collection is complete.

Safe against the process being killed at any moment; not against power loss (no fsync).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from craft_data.features import REWARD
from craft_data.lerobot_io import create_dataset, resume_dataset, save_episode_arrays
from craft_data.shards import is_sharded, sharded_meta_episodes
from craft_data.staging import STATE_DIR, staged_indices, staging_dir, staging_path

SETTINGS_FILE = Path("meta/craft_collection.json")
# lerobot rewrites these in place on every save_episode; everything else it writes is new files.
MUTABLE_META = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")


class CollectionError(ValueError):
    """A collection directory that cannot be created or resumed as asked."""


@dataclass(frozen=True)
class CollectionStatus:
    complete: bool
    committed: int  # meta-episodes durably in the dataset
    staged: int  # finished meta-episodes waiting in staging
    total: int
    settings: dict
    backend: str = "local"  # "ray": a sharded collection (craft_data.shards)


def read_settings(root: Path) -> dict | None:
    path = Path(root) / SETTINGS_FILE
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def collection_status(root: Path) -> CollectionStatus | None:
    """The state of a ``craft collect`` output directory, or None if it is not one."""
    root = Path(root)
    settings = read_settings(root)
    if settings is None:
        return None
    total = settings["total_meta_episodes"]
    state = root / STATE_DIR
    if not state.exists():
        return CollectionStatus(True, total, 0, total, settings)
    if is_sharded(root):  # finished shards wait to be merged: staged, in this report
        return CollectionStatus(False, 0, sharded_meta_episodes(root), total, settings, "ray")
    commit = _latest_commit(state)
    committed = commit[0] if commit else 0
    staged = sum(1 for i in staged_indices(root) if i >= committed)
    return CollectionStatus(False, committed, staged, total, settings)


def _write_json_atomic(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    os.replace(tmp, path)


def _latest_commit(state: Path, upto: int | None = None) -> tuple[int, Path] | None:
    """The newest complete commit (of at most ``upto`` meta-episodes, if given)."""
    commits = state / "commits"
    done = [
        (int(p.name), p) for p in commits.glob("[0-9]*") if (p / "manifest.json").is_file()
    ] if commits.exists() else []
    if upto is not None:
        done = [d for d in done if d[0] <= upto]
    return max(done) if done else None


def _dataset_files(root: Path) -> dict[str, int]:
    return {
        str(p.relative_to(root)): p.stat().st_size
        for p in root.rglob("*")
        if p.is_file() and not p.relative_to(root).parts[0].startswith(STATE_DIR)
    }


class CollectionStore:
    """Appends staged meta-episodes to the dataset at ``root`` in order, with commits."""

    def __init__(self, root: Path, repo_id: str, commit_every_frames: int,
                 keep_commits: int = 1) -> None:
        self.root = Path(root)
        # > 1: older commits stay, so that recover(upto=...) can roll back further (a trainer
        # whose checkpoint lags the data it wrote)
        self.keep_commits = keep_commits
        self.state = self.root / STATE_DIR
        self.repo_id = repo_id
        self.commit_every_frames = commit_every_frames
        self.dataset = None
        self.committed = 0  # meta-episodes durably in the dataset
        self.written = 0  # meta-episodes appended (committed or not)
        self._frames_since_commit = 0

    # -- start and recovery ---------------------------------------------------------------------

    @classmethod
    def create(cls, root: Path, repo_id: str, features: dict, settings: dict,
               commit_every_frames: int, keep_commits: int = 1) -> CollectionStore:
        """Create the dataset and its first commit in a sibling directory, then rename it into
        place: a kill during creation leaves no half-made ``root``."""
        root = Path(root)
        building = root.with_name(f".{root.name}.craft-creating")
        shutil.rmtree(building, ignore_errors=True)
        dataset = create_dataset(building, repo_id, features)
        dataset.finalize()
        _write_json_atomic(building / SETTINGS_FILE, settings)
        (building / STATE_DIR / "staging").mkdir(parents=True)
        store = cls(building, repo_id, commit_every_frames, keep_commits)
        store._record_commit(0)
        os.rename(building, root)
        store = cls(root, repo_id, commit_every_frames, keep_commits)
        store.dataset = resume_dataset(root, repo_id)
        return store

    @classmethod
    def recover(cls, root: Path, repo_id: str, commit_every_frames: int,
                upto: int | None = None, keep_commits: int = 1) -> CollectionStore:
        """Roll an interrupted collection back to its last commit (of at most ``upto``
        meta-episodes, if given) and reopen it for writing."""
        store = cls(root, repo_id, commit_every_frames, keep_commits)
        commit = _latest_commit(store.state, upto)
        if commit is None:
            raise CollectionError(f"{root} has no commit to resume from"
                                  + ("" if upto is None else f" with at most {upto} "
                                     "meta-episodes"))
        store.committed, commit_dir = commit
        store.written = store.committed
        manifest = json.loads((commit_dir / "manifest.json").read_text())
        for rel in _dataset_files(store.root):
            if rel not in manifest["files"]:
                (store.root / rel).unlink()
        for rel in MUTABLE_META:
            if (commit_dir / rel).is_file():
                shutil.copyfile(commit_dir / rel, store.root / rel)
        for rel, size in _dataset_files(store.root).items():
            if manifest["files"].get(rel) != size:
                raise CollectionError(f"{store.root / rel} changed after its last commit; "
                                      "the collection cannot be resumed safely")
        missing = set(manifest["files"]) - set(_dataset_files(store.root))
        if missing:
            raise CollectionError(f"files of the last commit are missing: {sorted(missing)[:3]}")
        for p in sorted(store.root.rglob("*"), reverse=True):  # empty dirs of rolled-back files
            in_state = p.relative_to(store.root).parts[0].startswith(STATE_DIR)
            if p.is_dir() and not in_state and not any(p.iterdir()):
                p.rmdir()
        for p in commit_dir.parent.iterdir():  # rolled-back commits, and unfinished ones
            if not p.name.isdigit() or int(p.name) > store.committed:
                shutil.rmtree(p)
        staging = staging_dir(store.root)
        staging.mkdir(exist_ok=True)
        for p in staging.iterdir():
            if ".tmp" in p.name or int(p.name[3:9]) < store.committed:
                p.unlink()
        store.dataset = resume_dataset(store.root, repo_id)
        return store

    @classmethod
    def reopen(cls, root: Path, repo_id: str, commit_every_frames: int, settings: dict,
               keep_commits: int = 1) -> CollectionStore:
        """Open a complete collection for more meta-episodes (its settings replaced)."""
        root = Path(root)
        status = collection_status(root)
        if status is None or not status.complete:
            raise CollectionError(f"{root} is not a complete collection")
        _write_json_atomic(root / SETTINGS_FILE, settings)
        store = cls(root, repo_id, commit_every_frames, keep_commits)
        (store.state / "staging").mkdir(parents=True, exist_ok=True)
        store.committed = store.written = status.total
        store._record_commit(status.total)
        store.dataset = resume_dataset(root, repo_id)
        return store

    # -- writing ---------------------------------------------------------------------------------

    def staged(self) -> set[int]:
        return {i for i in staged_indices(self.root) if i >= self.committed}

    def append(self, index: int, task: str, episodes: list[dict[str, np.ndarray]],
               final: bool) -> None:
        """Append meta-episode ``index`` (the next one) as its episodes; commit when due."""
        if index != self.written:
            raise CollectionError(f"meta-episode {index} arrived out of order "
                                  f"({self.written} is next)")
        for columns in episodes:
            save_episode_arrays(self.dataset, task, columns)
            self._frames_since_commit += len(columns[REWARD])
        self.written = index + 1
        if final:
            self.complete()
        elif self._frames_since_commit >= self.commit_every_frames:
            self.commit()

    def commit(self) -> None:
        """Make everything appended so far durable: finalize, record, reopen."""
        self.dataset.finalize()
        self._record_commit(self.written)
        for i in staged_indices(self.root):
            if i < self.written:
                staging_path(self.root, i).unlink()
        self.committed = self.written
        self._frames_since_commit = 0
        self.dataset = resume_dataset(self.root, self.repo_id)

    def _record_commit(self, committed: int) -> None:
        commits = self.state / "commits"
        tmp = commits / f".tmp-{committed:06d}"
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "meta").mkdir(parents=True)
        for rel in MUTABLE_META:
            if (self.root / rel).is_file():
                shutil.copyfile(self.root / rel, tmp / rel)
        _write_json_atomic(tmp / "manifest.json",
                           {"committed": committed, "files": _dataset_files(self.root)})
        final = commits / f"{committed:06d}"
        shutil.rmtree(final, ignore_errors=True)
        os.rename(tmp, final)
        kept = sorted(p for p in commits.iterdir() if p.name.isdigit())[-self.keep_commits:]
        for p in commits.iterdir():
            if p not in kept:
                shutil.rmtree(p)

    def complete(self) -> None:
        """The last meta-episode is appended: finalize and drop the recovery state. The dataset
        is whole before ``.craft/`` goes, so a kill in between leaves a resumable collection."""
        self.dataset.finalize()
        self._record_commit(self.written)
        self.committed = self.written
        done = self.state.with_name(STATE_DIR + "-done")
        os.rename(self.state, done)  # atomic: from here on the collection reads as complete
        shutil.rmtree(done)
