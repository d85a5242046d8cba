"""What the rewards of a probe set can say of its goals: the ideal reward reader's ceiling.

For collections made with ``craft collect --relabel K`` (K + 1 = the variations of the split,
so that every goal of the split is a candidate), prints, per task and at each position, the
R^2 of the ideal reward reader's goal (``goal_r2_ideal``: the mean of the candidate goals
whose rewards on the context's states agree with the rewards seen so far) and the share of
contexts whose rewards rule out no candidate at all (``goal_blind``); then, at p = H, the mean
over the tasks, which is what the 3-task bar of ``docs/belief_recipe.md`` averages. No belief
is involved: these are figures of the data, the same for every model probed on it.

    python bench/goal_ceiling.py runs/ceiling/test-noise1-rl49 runs/ceiling/test-random-rl49 \\
      --horizon 150 --tolerance 0.001,0.1,0.5
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from belief_recipe import probe_positions  # the same positions as the recipe sweep's

from craft_data.contexts import load_contexts
from pipelines.probe import IDEAL_METRICS, IDEAL_TOLERANCE, ideal_reward_figures


def fewer_candidates(groups: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """A copy of ``relabel_groups`` (C, K) with each context's relabelled views cut to
    ``count - 1`` drawn at random (the rest marked padding, which the reader ignores): the
    ceiling with fewer candidate goals. A finite set of candidates flatters the reader where
    the rewards tell only one number of the goal (its distance from the object, say): that
    number still singles one out. How the ceiling falls as candidates are added shows how
    much of it is that."""
    rng = np.random.default_rng(seed)
    groups = groups.copy()
    for c in range(len(groups)):
        views = np.flatnonzero(groups[c] != -1)
        if len(views) >= count:
            groups[c, rng.choice(views, len(views) - (count - 1), replace=False)] = -1
    return groups


def fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", type=Path, nargs="+", help="relabelled probe collections")
    parser.add_argument("--horizon", type=int, required=True, help="H, steps per episode")
    parser.add_argument("--tolerance", default=str(IDEAL_TOLERANCE),
                        help="rewards closer than this (reward units) do not tell goals apart; "
                        "comma-separated for several: how precisely a reader must read them")
    parser.add_argument("--candidates", default="",
                        help="comma-separated counts of candidate goals per context to try "
                        "(a random subset of the relabelled ones); default: all")
    args = parser.parse_args()
    positions = probe_positions(args.horizon)
    tolerances = [float(t) for t in args.tolerance.split(",")]
    counts = [int(c) for c in args.candidates.split(",") if c] or [None]
    for dataset in args.datasets:
        data = load_contexts([dataset], with_goals=True, with_relabels=True)
        all_groups = data.relabel_groups
        for tolerance, count in ((t, c) for t in tolerances for c in counts):
            tick = time.perf_counter()
            data.relabel_groups = (all_groups if count is None
                                   else fewer_candidates(all_groups, count))
            result = ideal_reward_figures(data, positions, tolerance)
            candidates = 1 + int((data.relabel_groups != -1).sum(1).min())
            print_ceiling(dataset, data.num_contexts, candidates, tolerance, result, positions,
                          args.horizon, time.perf_counter() - tick)


def print_ceiling(dataset: Path, contexts: int, candidates: int, tolerance: float,
                  result: dict, positions: list[int], horizon: int, seconds: float) -> None:
    print(f"\n{dataset}: {contexts} contexts, at least {candidates} candidate goals each, "
          f"tolerance {tolerance:g} ({seconds:.1f} s)")
    print("task".ljust(24) + "metric".ljust(15) + "".join(f"p={p}".rjust(8)
                                                        for p in positions))
    for task, figures in result["per_task"].items():
        for metric in IDEAL_METRICS:
            print(task.ljust(24) + metric.ljust(15)
                  + "".join(fmt(figures[metric][p]).rjust(8) for p in positions))
    at_h = [f["goal_r2_ideal"][horizon] for f in result["per_task"].values()]
    at_h = [v for v in at_h if v is not None]
    if at_h:
        print(f"mean over the {len(at_h)} task(s) of goal_r2_ideal at p = H = {horizon}: "
              f"{sum(at_h) / len(at_h):.3f}")


if __name__ == "__main__":
    main()
