"""Does a pretrained, frozen CRAFT belief help PPO where only the reward reveals the task?

    python bench/learning_check.py --out runs/learning-check [--frames 500000] [--seed 0]
        [--ppo-seeds 0 1]

ML1 ``reach-v3``: MetaWorld's ML benchmarks hide the goal (it is zeroed in the observation),
so a policy can find it only through the rewards. The script

1. collects scripted ``reach-v3`` meta-episodes (50 training variations, 3 episodes of
   ``--max-steps``; action noise 0, 0.5, 1, 2, cycled) and uniform-random ones,
2. pretrains ``craft`` on both (``craft pretrain``),
3. runs ``craft finetune`` twice at once, same frames, seeds and environments:
   ``--belief none`` and ``--belief craft --belief-mode frozen``, for each of ``--ppo-seeds``
   (the data and the pretrained belief are those of ``--seed``; new PPO seeds reuse them),
4. prints both learning curves (means over the PPO seeds) and their end points (the mean of the
   last ``--tail`` updates), per seed and averaged: return, success, final-episode return and
   R_f - mean R.

Each step is skipped when its output already exists, so the script resumes. Goal:
``craft`` ends with a higher return and success than ``none``, and its final-episode return is
above its mean episode return.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def craft(*args: str, log: Path | None = None) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = open(log, "a") if log else subprocess.DEVNULL  # noqa: SIM115 - closed with the run
    return subprocess.Popen([sys.executable, "-m", "cli.main", *map(str, args)], cwd=REPO,
                            env=env, stdout=out, stderr=subprocess.STDOUT)


def wait(*procs: subprocess.Popen) -> None:
    for proc in procs:
        if proc.wait() != 0:
            raise SystemExit(f"{' '.join(map(str, proc.args[2:]))} failed ({proc.returncode})")


def end_points(run: Path, tail: int) -> dict:
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    last = records[-tail:]
    mean = {k: float(np.mean([r[k] for r in last]))
            for k in ("return", "success", "final_return", "final_success")}
    mean["final_minus_mean_return"] = mean["final_return"] - mean["return"]
    mean["frames"] = records[-1]["frames"]
    # a run's compute and writes (checkpoint_s: runs from before it was recorded lack it)
    mean["wall_s"] = sum(r["rollout_s"] + r["elbo_s"] + r["ppo_s"] + r["io_s"]
                         + r.get("checkpoint_s", 0.0) for r in records)
    return mean


def curve(run: Path, points: int) -> list[tuple[int, float, float]]:
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    edges = np.linspace(0, len(records), points + 1).astype(int)
    return [(records[b - 1]["frames"],
             float(np.mean([r["return"] for r in records[a:b]])),
             float(np.mean([r["success"] for r in records[a:b]])))
            for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/learning-check"))
    parser.add_argument("--frames", type=int, default=500_000)
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--episodes-per-meta", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--pretrain-steps", type=int, default=800)
    parser.add_argument("--seed", type=int, default=0, help="of the data and the pretraining")
    parser.add_argument("--ppo-seeds", type=int, nargs="+", default=[0],
                        help="seeds of the PPO runs, two at a time (none and craft)")
    parser.add_argument("--tail", type=int, default=10, help="updates averaged at the end")
    args = parser.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    log = out / "log.txt"
    shape = ["--episodes-per-meta", args.episodes_per_meta, "--max-steps", args.max_steps]
    start = time.perf_counter()

    scripted, random = out / "reach-scripted", out / "reach-random"
    if not scripted.exists():
        wait(craft("collect", scripted, "--benchmark", "reach-v3", "--split", "train",
                   "--variations", 50, "--meta-episodes", 4, *shape, "--noise", "0,0.5,1,2",
                   "--workers", 2, "--seed", args.seed, "--quiet", log=log))
    if not random.exists():
        wait(craft("collect", random, "--benchmark", "reach-v3", "--split", "train",
                   "--variations", 50, "--meta-episodes", 2, *shape, "--policy", "random",
                   "--workers", 2, "--seed", args.seed, "--quiet", log=log))
    pretrained = out / "pretrain-craft"
    if not (pretrained / "eval.json").exists():
        resume = ["--resume"] if pretrained.exists() else []
        wait(craft("pretrain", scripted, random, "--out", pretrained, "--belief", "craft",
                   "--steps", args.pretrain_steps, "--batch-size", 10, "--checkpoint-every",
                   100, "--seed", args.seed, "--quiet", *resume, log=log))
    prepared = time.perf_counter() - start

    frames_per_update = args.num_envs * args.episodes_per_meta * args.max_steps
    flags = {"none": ["--belief", "none"],
             "craft": ["--belief", "craft", "--belief-init", pretrained,
                       "--belief-mode", "frozen"]}
    runs = {(name, seed): out / f"ppo-{name}-seed{seed}"
            for seed in args.ppo_seeds for name in flags}
    for seed in args.ppo_seeds:  # both systems of a seed at once, one core each
        procs = []
        for name in flags:
            run = runs[name, seed]
            done = (run / "metrics.jsonl").exists() and end_points(run, 1)["frames"] >= (
                args.frames // frames_per_update * frames_per_update)
            if not done:
                resume = ["--resume"] if (run / "checkpoints" / "last").exists() else []
                procs.append(craft(
                    "finetune", "--out", run, *flags[name], "--benchmark", "reach-v3",
                    "--frames", args.frames, "--num-envs", args.num_envs, *shape,
                    "--workers", 1, "--seed", seed, "--checkpoint-every", 10,
                    "--no-experience", "--quiet", *resume, log=log))
        wait(*procs)
    print(f"reach-v3 (goal hidden), {args.num_envs} envs x {args.episodes_per_meta} episodes x "
          f"{args.max_steps} steps per meta-episode; data and pretraining seed {args.seed}, "
          f"PPO seeds {' '.join(map(str, args.ppo_seeds))}; data and pretraining "
          f"{prepared:.0f} s, whole script {time.perf_counter() - start:.0f} s")
    print("\nlearning curves (frames: mean return / success over each stretch, mean over seeds)")
    curves = {name: np.mean([curve(runs[name, s], 10) for s in args.ppo_seeds], axis=0)
              for name in flags}
    for (f, r0, s0), (_, r1, s1) in zip(curves["none"], curves["craft"], strict=True):
        print(f"  {f:>9,.0f}  none {r0:8.1f} / {s0:.3f}   craft {r1:8.1f} / {s1:.3f}")
    print(f"\nend points (mean of the last {args.tail} updates)")
    results = {f"{name}-seed{seed}": end_points(run, args.tail)
               for (name, seed), run in runs.items()}
    for name in flags:
        seeds = [results[f"{name}-seed{s}"] for s in args.ppo_seeds]
        results[name] = {k: float(np.mean([e[k] for e in seeds])) for k in seeds[0]}
    for name, e in results.items():
        print(f"  {name:<12} frames {e['frames']:,.0f}  return {e['return']:.1f}  success "
              f"{e['success']:.3f}  final return {e['final_return']:.1f}  R_f - mean R "
              f"{e['final_minus_mean_return']:+.1f}  final success {e['final_success']:.3f}  "
              f"({e['wall_s']:.0f} s of updates)")
    c, n = results["craft"], results["none"]
    print(f"\nmeans over seeds: craft return > none: {c['return'] > n['return']}; success > "
          f"none: {c['success'] > n['success']}; craft R_f > mean R: "
          f"{c['final_return'] > c['return']}")
    (out / "result.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
