"""Every accommodation of lerobot's (and tqdm's, datasets') behaviour, in one place.

Each one names the versions it was written for (``*_VERSIONS``, a PEP 440 specifier) and what
happens outside them: a speed-up or a cosmetic one falls back to lerobot's own unpatched path
(correct, maybe slower or noisier; one logged warning), one that keeps our files right refuses
with a ``ValueError`` rather than write something else. Whatever one replaces inside lerobot is
replaced only for the duration of its ``with`` block and restored on the way out.

- :func:`video_backend`: the video backend we name, so that lerobot does not probe torchcodec.
- :func:`fast_state_only_writes`: ``save_episode`` without its no-op costs (no images).
- :func:`quiet_aggregation`: lerobot's aggregation without its tqdm bars.
- :func:`aggregate_as_the_writer_writes`: lerobot's aggregation, its output made to read as a
  dataset written episode by episode.
- :func:`silence_lerobot_logging`: lerobot's and datasets' routine reports off, for a CLI.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import types
import weakref
from collections.abc import Callable, Iterator
from importlib import metadata
from pathlib import Path

import datasets
import lerobot.datasets.aggregate as _aggregate
import lerobot.datasets.dataset_writer as _dataset_writer
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import aggregate_stats
from lerobot.datasets.io_utils import write_stats, write_table_one_row_group_per_episode
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from packaging.specifiers import SpecifierSet
from packaging.version import Version

from craft_data.frames import data_files

log = logging.getLogger(__name__)

IMAGE_DTYPES = ("image", "video")

VIDEO_BACKEND_VERSIONS = SpecifierSet(">=0.6,<0.7")
FAST_WRITES_VERSIONS = SpecifierSet(">=0.6,<0.7")
QUIET_AGGREGATION_VERSIONS = SpecifierSet(">=0.6,<0.7")
AGGREGATION_REWRITE_VERSIONS = SpecifierSet(">=0.6.1,<0.7")

VIDEO_BACKEND = "pyav"  # never used to decode (no video here); naming it avoids the probe


@functools.cache
def installed_version(distribution: str) -> Version:
    """The installed version of ``distribution`` (read once: it does not change in a run)."""
    return Version(metadata.version(distribution))


def lerobot_in(versions: SpecifierSet) -> bool:
    # prereleases: a 0.6.2.dev build of the same series counts as 0.6.x
    return versions.contains(installed_version("lerobot"), prereleases=True)


_warned: set[str] = set()


def _warn_once(name: str, versions: SpecifierSet, fallback: str) -> None:
    if name not in _warned:
        _warned.add(name)
        log.warning("%s was written for lerobot %s, not %s: %s", name, versions,
                    installed_version("lerobot"), fallback)


def has_visual_features(features: dict) -> bool:
    return any(ft["dtype"] in IMAGE_DTYPES for ft in features.values())


# -- the video backend ---------------------------------------------------------------------------

def video_backend() -> str | None:
    """The ``video_backend`` to give lerobot's dataset constructors.

    lerobot (0.6) picks torchcodec when none is named, and where FFmpeg's libraries are missing
    its probe prints a long traceback on every dataset created or opened. Our datasets hold no
    video, so we name pyav and lerobot never probes.

    Written for lerobot ``VIDEO_BACKEND_VERSIONS``. Outside them: ``None``, lerobot's own
    default (a backend name we chose for one version might not be one in another); at worst
    the traceback is back, one logged warning says why.
    """
    if lerobot_in(VIDEO_BACKEND_VERSIONS):
        return VIDEO_BACKEND
    _warn_once("video_backend", VIDEO_BACKEND_VERSIONS, "lerobot's default backend instead")
    return None


# -- fast writes of state-only datasets ----------------------------------------------------------

def fast_writes_apply(dataset: LeRobotDataset) -> bool:
    """Whether :func:`fast_state_only_writes` skips anything for ``dataset``."""
    if has_visual_features(dataset.meta.features):
        return False
    if lerobot_in(FAST_WRITES_VERSIONS):
        return True
    _warn_once("fast_state_only_writes", FAST_WRITES_VERSIONS,
               "lerobot's unpatched writer instead (correct, slower)")
    return False


def _embed_unless_images(original: Callable[[datasets.Dataset], datasets.Dataset]):
    def embed_images(ep_dataset: datasets.Dataset) -> datasets.Dataset:
        # The swap is module-wide while it lasts: a dataset with images saved meanwhile (on
        # another thread) still gets lerobot's embedding.
        if any(isinstance(f, datasets.Image) for f in ep_dataset.features.values()):
            return original(ep_dataset)
        return ep_dataset
    return embed_images


# A task's index never changes once given, so a dataset's memo outlives each block; weakly
# keyed, it goes with the dataset's metadata.
_task_index_memos: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _memoised_task_index(meta, lookup: Callable[[str], int | None]
                         ) -> Callable[[str], int | None]:
    memo = _task_index_memos.setdefault(meta, {})

    def get_task_index(task: str) -> int | None:
        if task not in memo:
            index = lookup(task)
            if index is None:
                return None  # not yet added: ask again next time
            memo[task] = index
        return memo[task]
    return get_task_index


@contextlib.contextmanager
def fast_state_only_writes(dataset: LeRobotDataset) -> Iterator[None]:
    """lerobot's writer without its no-op costs, for a dataset without images or videos.

    lerobot's ``save_episode`` runs ``embed_images`` (a row-by-row ``datasets.map``, ~90% of
    its time) even when there is no image feature, where that map is the identity: we skip it.
    It also looks up the task index of every frame in a pandas frame (~20% of what remains): we
    memoise the lookup per dataset. Both are what profiling lerobot 0.6's writer found; the
    files equal those of lerobot's unpatched writer but for the datasets cache fingerprint
    that the skipped map stamps into the parquet metadata (no reader uses it).

    For the block only: ``dataset_writer.embed_images`` and ``dataset.meta.get_task_index``
    are lerobot's own again after it. Written for lerobot ``FAST_WRITES_VERSIONS``; outside
    them, or for a dataset with images or videos, nothing is replaced (lerobot's writer,
    correct and slower; one logged warning for the version).
    """
    if not fast_writes_apply(dataset):
        yield
        return
    meta = dataset.meta
    original_embed = _dataset_writer.embed_images
    had_own = "get_task_index" in vars(meta)
    own = vars(meta).get("get_task_index")
    _dataset_writer.embed_images = _embed_unless_images(original_embed)
    meta.get_task_index = _memoised_task_index(meta, meta.get_task_index)
    try:
        yield
    finally:
        _dataset_writer.embed_images = original_embed
        if had_own:
            meta.get_task_index = own
        else:
            del meta.get_task_index


# -- lerobot's aggregation -----------------------------------------------------------------------

@contextlib.contextmanager
def quiet_aggregation() -> Iterator[None]:
    """lerobot's ``aggregate_datasets`` without its tqdm bars on stderr (a CLI shows its own
    progress).

    ``TQDM_DISABLE=1`` cannot do it from here: tqdm reads its ``TQDM_*`` variables once, when
    ``tqdm.std`` is imported (its ``envwrap`` binds them into ``tqdm.__init__``'s defaults), not
    at each bar; set later, in-process, it changes nothing, and set before the import it would
    silence every bar of the process. So for the block the ``tqdm`` that lerobot's aggregate
    module imported is replaced by one whose bars are built disabled (still tqdm: any use of
    its API works), and restored after.

    Written for lerobot ``QUIET_AGGREGATION_VERSIONS`` (its aggregate module's bars are
    ``tqdm.tqdm(...)`` of the module-level ``import tqdm``); outside them, nothing is
    replaced and the bars show (one logged warning).
    """
    real = getattr(_aggregate, "tqdm", None)
    if not lerobot_in(QUIET_AGGREGATION_VERSIONS) or not isinstance(real, types.ModuleType):
        _warn_once("quiet_aggregation", QUIET_AGGREGATION_VERSIONS,
                   "lerobot's progress bars are shown")
        yield
        return
    _aggregate.tqdm = types.SimpleNamespace(tqdm=functools.partial(real.tqdm, disable=True))
    try:
        yield
    finally:
        _aggregate.tqdm = real


def aggregate_as_the_writer_writes(repo_id: str, roots: list[Path], aggr_root: Path) -> None:
    """The datasets at ``roots`` aggregated into ``aggr_root`` by lerobot's
    ``aggregate_datasets`` (quietly), its output then made to read exactly as one dataset
    written episode by episode, for lerobot 0.6.1's aggregation:

    - its data files pass through pandas and hold variable-size lists without the ``datasets``
      schema of the writer's fixed-size ones: cast back to the schema of a source's data file;
    - its ``meta/stats.json`` aggregates the sources' stats as they are, so the index columns'
      stats are those of a single source: recomputed from the merged per-episode stats (which
      lerobot does shift), as the writer aggregates them.

    Written for lerobot ``AGGREGATION_REWRITE_VERSIONS``. Outside them it refuses with a
    ``ValueError`` before aggregating anything: lerobot's output as it is would not read as
    the writer's, and our rewrite of another version's output might not be right.
    """
    if not lerobot_in(AGGREGATION_REWRITE_VERSIONS):
        raise ValueError(
            f"merging shards needs lerobot {AGGREGATION_REWRITE_VERSIONS} (its aggregation's "
            f"output is rewritten to read as the writer's), not {installed_version('lerobot')}: "
            "install a lerobot in that range, or collect without shards (--backend local)")
    roots = [Path(r) for r in roots]
    with quiet_aggregation():
        _aggregate.aggregate_datasets([repo_id] * len(roots), repo_id, roots=roots,
                                      aggr_root=aggr_root)
    _as_the_writer_writes(Path(aggr_root), like=data_files(roots[0])[0])


def _as_the_writer_writes(root: Path, like: Path) -> None:
    schema = pq.read_schema(like)
    for path in data_files(root):
        write_table_one_row_group_per_episode(pq.read_table(path).cast(schema), path)
    episode_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    episodes = pa.concat_tables(pq.read_table(p) for p in episode_files)
    order = np.argsort(episodes.column("episode_index").to_numpy(), kind="stable")
    columns = {name: episodes.column(name).to_pylist() for name in episodes.column_names
               if name.startswith("stats/")}
    per_episode = []
    for row in order:
        stats: dict[str, dict[str, np.ndarray]] = {}
        for name, values in columns.items():
            key, _, stat = name.removeprefix("stats/").rpartition("/")
            stats.setdefault(key, {})[stat] = np.atleast_1d(np.asarray(values[row]))
        per_episode.append(stats)
    write_stats(aggregate_stats(per_episode), root)


# -- logging -------------------------------------------------------------------------------------

def silence_lerobot_logging() -> None:
    """lerobot and datasets report routine work (INFO logs, datasets' progress bars); a CLI
    shows its own progress instead.

    Process-wide on purpose (a command calls it once, at its start) and through the libraries'
    public settings only: the ``lerobot`` logger's level and ``datasets.disable_progress_bars``
    (datasets >= 2), nothing replaced, so no version range is checked.
    """
    logging.getLogger("lerobot").setLevel(logging.ERROR)
    datasets.disable_progress_bars()
