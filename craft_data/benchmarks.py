"""MetaWorld benchmarks as plain lists of task variations.

Building a benchmark object is slow (``metaworld.ML10`` takes about 8 s: it instantiates every
environment class to draw the variations), so it is done once per command and the resulting
:class:`TaskVariations` (plain, picklable data) are handed to workers.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import metaworld
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

MULTI_TASK_BENCHMARKS = ("ML10", "ML45", "MT50")
SPLITS = ("train", "test", "all")
VARIATIONS_PER_TASK = 50
# ML1 draws its test variations apart from its train variations; with --split all they are
# numbered after the train ones so that (task, variation_index) stays unique in a dataset.
ML1_TEST_VARIATION_OFFSET = VARIATIONS_PER_TASK
# MetaWorld's observations and actions, the same in every v3 task
STATE_DIM = 39
ACTION_DIM = 4
GOAL_DIM = 3
GOAL_SLICE = slice(36, 39)  # where an observation holds the goal: its last 3 dims


def task_names() -> list[str]:
    """All MetaWorld v3 task names, each usable as an ML1 benchmark."""
    return sorted(ALL_V3_ENVIRONMENTS)


def benchmark_names() -> list[str]:
    return [*MULTI_TASK_BENCHMARKS, *task_names()]


@dataclass(frozen=True)
class TaskVariations:
    """One task of a benchmark split with its parametric variations, in benchmark order."""

    name: str  # MetaWorld task name, e.g. "reach-v3"
    split: str  # "train" or "test"
    variations: tuple[metaworld.Task, ...]
    first_variation_index: int = 0


def validate_benchmark(benchmark: str, split: str) -> None:
    if benchmark not in MULTI_TASK_BENCHMARKS and benchmark not in ALL_V3_ENVIRONMENTS:
        raise ValueError(
            f"unknown benchmark or task {benchmark!r}; valid: {', '.join(MULTI_TASK_BENCHMARKS)} "
            f"or one task name ({', '.join(task_names())})"
        )
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    if benchmark == "MT50" and split == "test":
        raise ValueError("MT50 has no test split; use --split train or all")


@lru_cache(maxsize=8)
def load_benchmark(benchmark: str, split: str, variations: int, seed: int
                   ) -> tuple[TaskVariations, ...]:
    """The first ``variations`` variations of every task of ``benchmark``'s ``split``.

    ``benchmark`` is ML10, ML45, MT50 or a task name (ML1). The benchmark is built with ``seed``,
    so the same seed always gives the same variations.
    """
    validate_benchmark(benchmark, split)
    if not 1 <= variations <= VARIATIONS_PER_TASK:
        raise ValueError(f"variations must be in 1..{VARIATIONS_PER_TASK}, got {variations}")
    if benchmark in MULTI_TASK_BENCHMARKS:
        bench = getattr(metaworld, benchmark)(seed=seed)
    else:
        bench = metaworld.ML1(benchmark, seed=seed)

    splits = ("train", "test") if split == "all" else (split,)
    result = []
    for split_name in splits:
        classes = bench.train_classes if split_name == "train" else bench.test_classes
        tasks = bench.train_tasks if split_name == "train" else bench.test_tasks
        offset = ML1_TEST_VARIATION_OFFSET if benchmark not in MULTI_TASK_BENCHMARKS and (
            split_name == "test" and split == "all"
        ) else 0
        for name in classes:
            of_task = [t for t in tasks if t.env_name == name][:variations]
            result.append(TaskVariations(name, split_name, tuple(of_task), offset))
    return tuple(result)
