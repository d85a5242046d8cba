"""``craft evaluate --agent scripted`` against plain stepping of the same episodes, in one run.

    .venv/bin/python bench/evaluate_overhead.py [--variations 50] [--episodes 2] [--out DIR]

The plain loop (``bench/collect_throughput.py``'s: ``env.step`` + the scripted policy with the
goal filled in, nothing recorded) runs the same tasks, variations, episodes and steps split over
the same number of processes (2); ``craft evaluate`` adds its meta-episode bookkeeping, worker
pipes and per-task statistics. Neither side counts the building of the benchmark object.
Goal (issue 5): evaluation wall time at most 1.3 x plain. The report of the evaluation is kept
in ``--out`` (the issue's full scripted reference report).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling bench script

from collect_throughput import parallel_plain_loops  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", default="ML10")
    parser.add_argument("--variations", type=int, default=50)
    parser.add_argument("--episodes", type=int, default=2, help="n_H")
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--num-envs", type=int, default=30, help="craft evaluate --num-envs")
    parser.add_argument("--out", type=Path, default=Path("runs/scripted-report"))
    args = parser.parse_args()
    from craft_data.benchmarks import load_benchmark
    from pipelines.evaluate import EvaluateConfig, evaluate, format_report

    shutil.rmtree(args.out, ignore_errors=True)
    # built before either side is timed (metaworld's benchmark object takes about 8 s; the plain
    # loop gets it from the same cache)
    tasks = load_benchmark(args.benchmark, "all", args.variations, 0)
    config = EvaluateConfig(out=args.out, agent="scripted", benchmark=args.benchmark,
                            split="all", variations=args.variations,
                            episodes_per_meta=args.episodes, max_steps=args.max_steps,
                            workers=args.workers, num_envs=args.num_envs,
                            show_progress=False)
    start = time.perf_counter()
    report = evaluate(config)
    evaluated = time.perf_counter() - start

    frames, plain = parallel_plain_loops(list(tasks), args.episodes, args.max_steps,
                                         args.workers)
    print(f"{args.benchmark}: {len(tasks)} tasks x {args.variations} variations x "
          f"{args.episodes} episodes x {args.max_steps} steps = {frames:,} frames, "
          f"{args.workers} processes")
    print(f"plain stepping      {plain:7.1f} s  {frames / plain:8,.0f} frames/s")
    print(f"craft evaluate      {evaluated:7.1f} s  {frames / evaluated:8,.0f} frames/s")
    print(f"evaluate / plain    {evaluated / plain:.2f}  (goal <= 1.3)")
    print(json.dumps({k: report[k] for k in ("train", "test", "total")}, indent=1))
    print(format_report(report).split("## Success rate")[1][:2000])


if __name__ == "__main__":
    main()
