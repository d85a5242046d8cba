"""Reading run directories for ``craft plot`` and ``craft compare``, and grouping seeds.

A run is a directory with ``metrics.jsonl`` (one JSON object per logged update, as
``craft finetune`` and ``craft pretrain`` write it) and ``config.json``; a report is the
``report.json`` of ``craft evaluate``, on its own or inside a run directory. Runs whose configs
are equal once the settings that only pick a random draw or a machine (``IGNORED_KEYS``: the
seed, the output path, the device, ...) are left out form one group: the seeds of one
configuration, shown as mean and standard deviation.

    records = [load_run(p) for p in ["runs/craft-s0", "runs/craft-s1", "runs/gru-s0"]]
    for group in group_runs(records):
        print(group.label, [r.name for r in group.runs])   # craft [craft-s0, craft-s1] ...
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipelines.rl import ORACLE, oracle_label

METRICS_FILE = "metrics.jsonl"
CONFIG_FILE = "config.json"
REPORT_FILE = "report.json"
# Settings that do not change what a run learns, only which random draw it is or where and how
# fast it ran: runs differing only in these are seeds of one configuration.
IGNORED_KEYS = frozenset({"seed", "out", "device", "workers", "env_workers", "resume",
                          "show_progress", "checkpoint_every", "experience", "eval_every",
                          "eval_variations", "log_every", "run", "report"})

# What a run's config meant where it lacks a belief config field added since (the field's
# default, the behaviour before it existed): a run recorded before a field was added and one
# recorded after, with its default, are seeds of one configuration. (The CRAFT fields, filled
# into other models' configs alike, change no comparison between those.)
BELIEF_FIELDS_BEFORE = {"cross_kv": "split", "cross_rope": True, "reward_state": False}
BELIEF_CONFIG_KEYS = ("belief_config", "model_config")  # finetune's and pretrain's


@dataclass
class RunRecord:
    """One run directory or report as read from disk."""

    name: str  # unique among the runs given (the directory name, or more of the path)
    path: Path
    config: dict
    metrics: list[dict] = field(default_factory=list)  # metrics.jsonl, in order
    report: dict | None = None  # report.json of craft evaluate, where there is one

    def series(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(frames, values) of the updates that logged ``key`` (a number) and ``frames``."""
        rows = [(r["frames"], r[key]) for r in self.metrics
                if isinstance(r.get(key), int | float) and isinstance(r.get("frames"), int | float)]
        if not rows:
            return np.zeros(0), np.zeros(0)
        frames, values = zip(*rows, strict=True)
        return np.asarray(frames, np.float64), np.asarray(values, np.float64)

    def has(self, key: str) -> bool:
        return any(isinstance(r.get(key), int | float) for r in self.metrics)


@dataclass
class RunGroup:
    """Runs that differ only in ``IGNORED_KEYS`` (seeds of one configuration)."""

    label: str
    runs: list[RunRecord]


def _read_jsonl(path: Path) -> list[dict]:
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path} line {number} is not valid JSON: {e}") from None
    return rows


def _read_json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path} holds no JSON object")
    return value


def load_run(path: str | Path, need_metrics: bool = True) -> RunRecord:
    """Read a run directory, a report directory or a ``report.json`` file.

    need_metrics: refuse a directory without ``metrics.jsonl`` (``craft plot`` draws curves from
    it); without it a ``report.json`` alone is enough (``craft compare``).
    """
    path = Path(path)
    if path.is_file() and path.name == REPORT_FILE:
        path = path.parent
    if not path.is_dir():
        raise ValueError(f"{path}: no such run directory")
    metrics_path, report_path = path / METRICS_FILE, path / REPORT_FILE
    if not metrics_path.is_file() and (need_metrics or not report_path.is_file()):
        wanted = METRICS_FILE if need_metrics else f"{METRICS_FILE} or {REPORT_FILE}"
        raise ValueError(f"{path} has no {wanted}: is it a run directory?")
    metrics = _read_jsonl(metrics_path) if metrics_path.is_file() else []
    report = _read_json(report_path) if report_path.is_file() else None
    config = _read_json(path / CONFIG_FILE) if (path / CONFIG_FILE).is_file() else {}
    if not config and report is not None:
        config = _report_identity(report)
    return RunRecord(name=path.name, path=path, config=config, metrics=metrics, report=report)


def _report_identity(report: dict) -> dict:
    """What a bare report was made from: its run's config where that run is still there."""
    config = dict(report.get("config") or {})
    run = config.get("run")
    if run and (Path(run) / CONFIG_FILE).is_file():
        return _read_json(Path(run) / CONFIG_FILE)
    return config


def load_runs(paths: Sequence[str | Path], need_metrics: bool = True) -> list[RunRecord]:
    """``load_run`` of each path, names made unique (``a/run`` and ``b/run``: ``a-run``...)."""
    if not paths:
        raise ValueError("give at least one run directory")
    records = [load_run(p, need_metrics) for p in paths]
    resolved = [r.path.resolve() for r in records]
    if len(set(resolved)) < len(resolved):
        raise ValueError("a run directory is given twice")
    for depth in range(1, 1 + max(len(p.parts) for p in resolved)):
        names = ["-".join(p.parts[-depth:]) for p in resolved]
        if len(set(names)) == len(names):
            break
    for record, name in zip(records, names, strict=True):
        record.name = name.lstrip("/-") or record.name
    return records


def identity(config: dict) -> str:
    """The config with ``IGNORED_KEYS`` left out and the belief config fields it predates
    filled in (``BELIEF_FIELDS_BEFORE``), as a canonical string."""
    kept = {k: v for k, v in config.items() if k not in IGNORED_KEYS}
    for key in BELIEF_CONFIG_KEYS:
        if isinstance(kept.get(key), dict):
            kept[key] = {**BELIEF_FIELDS_BEFORE, **kept[key]}
    return json.dumps(kept, sort_keys=True, default=str)


# a trailing seed marker that a common prefix leaves behind: "craft-s", "craft_seed", "craft-"
_SEED_TAIL = re.compile(r"([-_. ]+(seed|s)?|seed)$")


def group_label(names: Sequence[str]) -> str:
    """A group's name: the one run's name, or what the seeds' names share (``craft-s0``,
    ``craft-s1`` -> ``craft``), else the first name followed by ``+``."""
    if len(names) == 1:
        return names[0]
    prefix = names[0]
    for name in names[1:]:
        while not name.startswith(prefix):
            prefix = prefix[:-1]
    prefix = _SEED_TAIL.sub("", prefix)
    return prefix if prefix else f"{names[0]}+"


def group_runs(records: Sequence[RunRecord]) -> list[RunGroup]:
    """Runs with equal ``identity``, in the order their first run was given."""
    by_identity: dict[str, list[RunRecord]] = {}
    for record in records:
        by_identity.setdefault(identity(record.config), []).append(record)
    groups = [RunGroup(group_label([r.name for r in runs]), runs)
              for runs in by_identity.values()]
    labels = [g.label for g in groups]
    for g in groups:  # two configs whose names share the same stem stay apart
        if labels.count(g.label) > 1:
            g.label = "+".join(r.name for r in g.runs)
        if g.runs[0].config.get("belief") == ORACLE:  # never mistaken for a result
            g.label += f" [{oracle_label(g.runs[0].config.get('oracle_noise', 0.0))}]"
    return groups


def mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (n - 1); the std is None for a single value."""
    array = np.asarray(values, np.float64)
    return float(array.mean()), float(array.std(ddof=1)) if len(array) > 1 else None
