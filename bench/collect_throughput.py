"""Collection throughput: the plain scripted loop against ``craft collect``, in one run.

The plain loop is what the simulator and the scripted policy cost alone (``env.step`` +
``policy.get_action`` with the goal filled in, nothing recorded or written); ``craft collect``
adds recording, staging and lerobot's writer, and runs the simulation in worker processes.
Goals: ``--workers 1`` at least 0.9 of the plain loop, ``--workers 2`` at least 1.7 times it.

``--backend ray`` instead times ``craft collect --backend ray`` against the local backend with
the same ``--workers``, on a local Ray instance of ``--workers`` CPUs started first (as a
cluster would be up already; its start is printed apart). Goal: at least 0.85 of the local
backend. The Ray time includes its worker processes' start and imports (lerobot: the workers
write the shards), as every new ``craft collect`` job pays it.

    .venv/bin/python bench/collect_throughput.py --variations 3 --episodes 3
    .venv/bin/python bench/collect_throughput.py --backend ray --workers 2
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

# Heavy imports stay inside functions: spawned workers re-import this module, and a worker of
# `craft collect` imports only MetaWorld and numpy (as it does under the CLI).


def plain_loop(tasks, episodes: int, max_steps: int) -> tuple[int, float]:
    import numpy as np
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP

    from craft_data.benchmarks import GOAL_SLICE

    start = time.perf_counter()
    frames = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for task in tasks:
            env = ALL_V3_ENVIRONMENTS[task.name]()
            policy = ENV_POLICY_MAP[task.name]()
            for variation in task.variations:
                env.set_task(variation)
                for episode in range(episodes):
                    obs, _ = env.reset(seed=episode)
                    goal = env._get_pos_goal()
                    for _ in range(max_steps):
                        privileged = obs.copy()
                        privileged[GOAL_SLICE] = goal
                        obs, *_ = env.step(np.clip(policy.get_action(privileged), -1, 1))
                        frames += 1
    return frames, time.perf_counter() - start


def parallel_plain_loops(tasks, episodes: int, max_steps: int, processes: int
                         ) -> tuple[int, float]:
    """The plain loop split over processes, nothing written: the machine's ceiling."""
    shares = [tasks[i::processes] for i in range(processes)]
    start = time.perf_counter()
    with ProcessPoolExecutor(processes, mp_context=get_context("spawn")) as pool:
        frames = sum(f for f, _ in pool.map(plain_loop, shares, [episodes] * processes,
                                           [max_steps] * processes))
    return frames, time.perf_counter() - start


def timed_collect(out: Path, workers: int, args, backend: str = "local") -> tuple[int, float]:
    from pipelines.collect import CollectConfig, collect

    config = CollectConfig(out=out, benchmark=args.benchmark, split="all",
                           variations=args.variations, episodes_per_meta=args.episodes,
                           max_steps=args.max_steps, workers=workers, seed=args.seed,
                           backend=backend)
    start = time.perf_counter()
    result = collect(config, show_progress=False)
    return result.frames, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", default="ML10")
    parser.add_argument("--variations", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=3, help="episodes per meta-episode")
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="ray: the ray backend against the local one (same --workers)")
    parser.add_argument("--workers", type=int, default=2, help="--backend ray only")
    parser.add_argument("--rounds", type=int, default=1,
                        help="--backend ray: alternate local and ray this often")
    args = parser.parse_args()
    if args.backend == "ray":
        ray_against_local(args)
        return
    from craft_data.benchmarks import load_benchmark

    tasks = load_benchmark(args.benchmark, "all", args.variations, args.seed)  # built once
    rows = [("plain loop (1 process)", *plain_loop(tasks, args.episodes, args.max_steps))]
    tmp = Path(tempfile.mkdtemp(prefix="craft-bench-"))
    try:
        for workers in (1, 2):
            rows.append((f"craft collect --workers {workers}",
                         *timed_collect(tmp / f"w{workers}", workers, args)))
    finally:
        shutil.rmtree(tmp)
    rows.append(("plain loop, 2 processes", *parallel_plain_loops(tasks, args.episodes,
                                                                   args.max_steps, 2)))

    base = rows[0][1] / rows[0][2]
    print(f"workload: {args.benchmark}, {len(tasks)} tasks x {args.variations} variations x "
          f"{args.episodes} episodes x {args.max_steps} steps = {rows[0][1]:,} frames")
    print(f"{'':28} {'frames':>9} {'seconds':>8} {'frames/s':>9} {'vs plain':>9}")
    for name, frames, seconds in rows:
        rate = frames / seconds
        print(f"{name:28} {frames:>9,} {seconds:>8.1f} {rate:>9,.0f} {rate / base:>9.2f}")
    print("goals: --workers 1 >= 0.90 x plain, --workers 2 >= 1.70 x plain; the last row is "
          "what 2 processes can simulate here with nothing written")


def ray_against_local(args) -> None:
    """The same collection with both backends and the same worker count, alternated."""
    import ray

    start = time.perf_counter()
    ray.init(num_cpus=args.workers, include_dashboard=False, logging_level="WARNING")
    ray_start = time.perf_counter() - start
    tmp = Path(tempfile.mkdtemp(prefix="craft-bench-"))
    rates: dict[str, list[float]] = {"local": [], "ray": []}
    try:
        print(f"{'round':>5} {'backend':>8} {'frames':>9} {'seconds':>8} {'frames/s':>9}")
        for r in range(args.rounds):
            for backend in ("local", "ray"):
                frames, seconds = timed_collect(tmp / f"{backend}-{r}", args.workers, args,
                                                backend)
                rates[backend].append(frames / seconds)
                print(f"{r:>5} {backend:>8} {frames:>9,} {seconds:>8.1f} "
                      f"{frames / seconds:>9,.0f}")
    finally:
        shutil.rmtree(tmp)
        ray.shutdown()
    local, remote = (statistics.median(rates[b]) for b in ("local", "ray"))
    print(f"workload: {args.benchmark}, {args.variations} variations x {args.episodes} episodes "
          f"x {args.max_steps} steps per task; --workers {args.workers}; Ray instance started "
          f"in {ray_start:.1f} s (not counted)")
    print(f"ray / local = {remote / local:.2f} (median frames/s over {args.rounds} round(s); "
          "goal >= 0.85)")


if __name__ == "__main__":
    main()
