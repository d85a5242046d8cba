"""A collection made of shards: finished LeRobot datasets of consecutive meta-episodes, merged
with lerobot's own aggregation into the one dataset (``craft collect --backend ray``).

Layout of a sharded collection in progress (an empty LeRobot dataset until the merge, with
``meta/craft_collection.json``, as a local collection starts)::

    OUT/.craft/shards/000000-000004/   meta-episodes 0..3 as a finished LeRobot dataset
    OUT/.craft/merged/                 all shards aggregated, its files not yet moved into OUT

A shard is built on whichever machine ran it and arrives here as its files' bytes
(:func:`pack_dataset`), so no filesystem is shared with the workers. It is written under a
temporary name and renamed: a shard directory is whole or absent, so a killed driver keeps every
finished shard and a resumed one re-runs only the meta-episodes no shard holds. Once every
meta-episode is in a shard they are aggregated (``.craft/merging``, renamed ``.craft/merged``
when done), the merged files are moved into OUT and ``.craft/`` goes: each step is safe to
repeat after a kill at any moment. Shard boundaries do not change the frames: aggregation
concatenates the shards in canonical order.

Kept free of Ray: the driver (``pipelines.collect``) schedules the shards.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from craft_data.lerobot_compat import aggregate_as_the_writer_writes
from craft_data.lerobot_io import create_dataset
from craft_data.staging import STATE_DIR

SHARDS_DIR = Path(STATE_DIR) / "shards"
MERGING_DIR = Path(STATE_DIR) / "merging"
MERGED_DIR = Path(STATE_DIR) / "merged"
TEMP_PREFIX = "craft-shard-"  # worker-side build directories: craft-shard-PID-XXXX


def shards_dir(root: Path) -> Path:
    return Path(root) / SHARDS_DIR


def is_sharded(root: Path) -> bool:
    """Whether the collection at ``root`` is a sharded one in progress."""
    return shards_dir(root).is_dir()


def shard_path(root: Path, start: int, end: int) -> Path:
    return shards_dir(root) / f"{start:06d}-{end:06d}"


def finished_shards(root: Path) -> list[tuple[int, int]]:
    """(start, end) of every finished shard, end exclusive, in order."""
    directory = shards_dir(root)
    if not directory.is_dir():
        return []
    ranges = []
    for p in directory.iterdir():
        start, sep, end = p.name.partition("-")
        if sep and start.isdigit() and end.isdigit():
            ranges.append((int(start), int(end)))
    return sorted(ranges)


def sharded_meta_episodes(root: Path) -> int:
    return sum(end - start for start, end in finished_shards(root))


def missing_ranges(done: list[tuple[int, int]], total: int) -> list[tuple[int, int]]:
    """The stretches of 0..total-1 that no finished shard covers."""
    gaps, position = [], 0
    for start, end in sorted(done):
        if start > position:
            gaps.append((position, start))
        position = max(position, end)
    if position < total:
        gaps.append((position, total))
    return gaps


def plan_shards(gaps: list[tuple[int, int]], count: int) -> list[tuple[int, int]]:
    """The gaps cut into ``count`` shards of (nearly) equal size, or more where a cut falls
    inside a gap; every shard lies in one gap."""
    total = sum(end - start for start, end in gaps)
    count = max(1, min(count, total))
    cuts = {round(k * total / count) for k in range(1, count)}  # in remaining meta-episodes
    shards, seen = [], 0
    for start, end in gaps:
        first = start
        for i in range(start + 1, end):
            if seen + (i - start) in cuts:
                shards.append((first, i))
                first = i
        shards.append((first, end))
        seen += end - start
    return shards


def create_sharded(root: Path, repo_id: str, features: dict, settings_file: Path,
                   settings: dict) -> None:
    """A new sharded collection: an empty LeRobot dataset (as a local collection starts), its
    settings (as ``CollectionStore.create`` writes them) and an empty shard directory, made in
    a sibling directory and renamed into place (a kill leaves no half-made ``root``)."""
    root = Path(root)
    building = root.with_name(f".{root.name}.craft-creating")
    shutil.rmtree(building, ignore_errors=True)
    create_dataset(building, repo_id, features).finalize()
    (building / settings_file).write_text(json.dumps(settings, indent=2, sort_keys=True))
    (building / SHARDS_DIR).mkdir(parents=True)
    os.rename(building, root)


# -- building a shard (on a worker) --------------------------------------------------------------

def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def shard_build_dir() -> Iterator[Path]:
    """A temporary directory for one shard on the worker's machine. Build directories left by
    workers that were killed (their process is gone) are removed first."""
    base = Path(tempfile.gettempdir())
    for p in base.glob(f"{TEMP_PREFIX}*"):
        pid = p.name[len(TEMP_PREFIX):].partition("-")[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)
    path = Path(tempfile.mkdtemp(prefix=f"{TEMP_PREFIX}{os.getpid()}-"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def pack_dataset(root: Path) -> dict[str, bytes]:
    """Every file of the dataset at ``root``, by relative path: what a worker sends back."""
    root = Path(root)
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


# -- on the driver -------------------------------------------------------------------------------

def write_shard(root: Path, start: int, end: int, files: dict[str, bytes]) -> None:
    """Store a finished shard: written under a temporary name, then renamed (whole or absent).
    A shard already there (the same meta-episodes, the same frames) is kept."""
    final = shard_path(root, start, end)
    if final.exists():
        return
    tmp = final.with_name(f".tmp-{final.name}-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    for rel, data in files.items():
        path = tmp / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    os.rename(tmp, final)


def merge_shards(root: Path, repo_id: str, total: int) -> None:
    """Aggregate the shards covering meta-episodes 0..total-1 into ``root`` and drop the
    collection state: from here on ``root`` is the finished dataset. Safe to re-run after a
    kill at any point."""
    root = Path(root)
    merged = root / MERGED_DIR
    if not merged.is_dir():
        ranges = finished_shards(root)
        if missing_ranges(ranges, total) or sum(e - s for s, e in ranges) != total:
            raise RuntimeError(f"the shards of {root} do not cover meta-episodes 0..{total - 1} "
                               f"exactly once: {ranges}")
        merging = root / MERGING_DIR
        shutil.rmtree(merging, ignore_errors=True)
        roots = [shard_path(root, s, e) for s, e in ranges]
        # lerobot's aggregation, its output cast and its stats recomputed as the writer's
        aggregate_as_the_writer_writes(repo_id, roots, merging)
        os.rename(merging, merged)
    for path in sorted(merged.rglob("*")):
        if path.is_file():
            target = root / path.relative_to(merged)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
    state = root / STATE_DIR
    done = state.with_name(STATE_DIR + "-done")
    os.rename(state, done)  # atomic: from here on the collection reads as complete
    shutil.rmtree(done)

