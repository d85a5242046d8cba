"""Which tasks a belief was trained on, and the check that keeps test tasks held out of it.

A belief's record (``BeliefModel.trained_on``, saved in its checkpoint's config.json and so
pushed with it) maps each task it was trained on to the benchmark splits its data came from:

    {"tasks": {"reach-v3": ["train"], "door-open-v3": ["unknown"]},
     "datasets": [{"dataset": "runs/ml10", "benchmark": "ML10", "split": "train",
                   "variations": 50}, ...]}

``craft collect`` datasets say each task's split (``meta/craft_collection.json``); any other
dataset (an MCAP import, a hub dataset) gives its task names with the split "unknown", which
counts as seen for both splits. A belief without a record (an older or foreign checkpoint) has
unknown pretraining tasks: it is scored, and the report says so.

``craft evaluate`` and ``craft finetune --eval-every`` refuse to score a test task that the
belief was trained on, unless ``--allow-seen-tasks`` is given; then the report names them.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from craft_data.benchmarks import MULTI_TASK_BENCHMARKS, TaskVariations
from craft_data.hub import resolve_dataset

UNKNOWN = "unknown"
COLLECTION_SETTINGS = Path("meta") / "craft_collection.json"


def collection_settings(dataset: str | Path) -> dict:
    """A ``craft collect`` dataset's recorded settings; {} for any other dataset."""
    path = Path(resolve_dataset(dataset)) / COLLECTION_SETTINGS
    try:
        settings = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return settings if isinstance(settings, dict) else {}


def dataset_task_splits(settings: dict, task_names: Iterable[str]) -> dict[str, list[str]]:
    """Task -> the splits of its frames in a dataset with these ``collection_settings``, for
    the tasks it holds.

    A collection over ML1 with ``--split all`` holds both splits of its task; a dataset that
    does not say ({} settings) gives "unknown".
    """
    recorded = settings.get("tasks") if isinstance(settings.get("tasks"), dict) else {}
    ml1_all = settings.get("split") == "all" and not any(
        name.strip() in MULTI_TASK_BENCHMARKS for name in str(settings.get("benchmark")).split(","))
    splits = {}
    for name in task_names:
        if name not in recorded:
            splits[name] = [UNKNOWN]
        elif ml1_all:
            splits[name] = ["train", "test"]
        else:
            splits[name] = [str(recorded[name])]
    return splits


def pretraining_record(datasets: list[str], tasks_of: dict[str, Iterable[str]]) -> dict:
    """The record of a belief trained on ``datasets`` (``tasks_of``: dataset -> its tasks)."""
    tasks: dict[str, set[str]] = {}
    sources = []
    for dataset in datasets:
        settings = collection_settings(dataset)
        for name, splits in dataset_task_splits(settings, tasks_of[dataset]).items():
            tasks.setdefault(name, set()).update(splits)
        sources.append({"dataset": str(dataset),
                        **{k: settings.get(k) for k in ("benchmark", "split", "variations")}})
    return {"tasks": {k: sorted(v) for k, v in sorted(tasks.items())}, "datasets": sources}


def checkpoint_record(checkpoint: Path) -> dict | None:
    """The ``trained_on`` record of a belief checkpoint directory, read as JSON only."""
    try:
        meta = json.loads((Path(checkpoint) / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{checkpoint}/config.json: unreadable belief config: {e}") from None
    record = meta.get("trained_on") if isinstance(meta, dict) else None
    return record if isinstance(record, dict) else None


def with_online_training(record: dict | None, tasks: list[TaskVariations]) -> dict | None:
    """The record after online ELBO updates on ``tasks`` (a finetune run's training tasks).

    A belief learnt from scratch starts from an empty record; one of unknown pretraining stays
    unknown (None), since what it saw before cannot be told.
    """
    if record is None:
        return None
    merged = {k: set(v) for k, v in record.get("tasks", {}).items()}
    for task in tasks:
        merged.setdefault(task.name, set()).add(task.split)
    return {**record, "tasks": {k: sorted(v) for k, v in sorted(merged.items())}}


def seen_test_tasks(record: dict | None, tasks: list[TaskVariations]) -> list[str] | None:
    """The test tasks of ``tasks`` that the belief was trained on; None if not known."""
    if record is None:
        return None
    trained = record.get("tasks", {})
    return sorted({t.name for t in tasks if t.split == "test"
                   and ({"test", UNKNOWN} & set(trained.get(t.name, ())))})


def check_held_out(record: dict | None, tasks: list[TaskVariations], allow_seen: bool,
                   scored_by: str) -> dict:
    """Refuse (ValueError) to score test tasks the belief was trained on, unless allowed.

    Returns what the report says of it: ``pretraining_tasks`` (the record's tasks, or
    "unknown") and ``seen_test_tasks`` (those scored although seen, with ``allow_seen``).
    """
    seen = seen_test_tasks(record, tasks)
    if seen and not allow_seen:
        raise ValueError(f"{scored_by} would score test task(s) {', '.join(seen)} that the "
                         "belief was trained on; score held-out tasks (--split train, or a "
                         "belief pretrained on the training split), or pass --allow-seen-tasks "
                         "to score them anyway (the report then says so)")
    return {"pretraining_tasks": UNKNOWN if record is None else record.get("tasks", {}),
            "seen_test_tasks": seen or []}
