"""``craft evaluate --agent scripted`` against plain stepping of the same episodes, in one run.

    .venv/bin/python bench/evaluate_overhead.py [--variations 50] [--episodes 2] [--out DIR]

The plain loop (``env.step`` + the scripted policy with the goal filled in, one environment
per task, nothing recorded) plays the same episodes as the evaluation: the same tasks,
variations and reset seeds, split over the same number of processes (2), and proves it: every
episode's return must equal the evaluation's. Its processes get the tasks by a static split
(every other task), as a hand-written loop would; their times are printed. ``craft evaluate``
adds its meta-episode bookkeeping, worker pipes and per-task statistics; its scripted policies
play whole meta-episodes in the workers. ``--per-step 1 2`` also times the path a policy takes
(one round trip per step, in that many overlapping groups), on the same episodes. Neither side
counts the building of the benchmark object; the plain side's time includes starting its
processes.
Goal: evaluation wall time at most 1.3 x plain. The report of the evaluation is kept in
``--out`` (the full scripted reference report).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

# Heavy imports stay inside functions: the spawned processes of the plain loop re-import this
# module.


def plain_loop(tasks, variations: int, episodes: int, max_steps: int, seed: int
               ) -> tuple[int, float, dict]:
    """The episodes ``craft evaluate --agent scripted`` plays on ``tasks``, stepped directly;
    (frames, seconds, {(task key, variation): episode returns})."""
    import numpy as np
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP

    from craft_data.rollout import scripted_action
    from pipelines.rl.scoring import meta_episode_seed

    start = time.perf_counter()
    frames, returns = 0, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        for key, task in tasks:
            env = ALL_V3_ENVIRONMENTS[task.name]()
            env.max_path_length = max(env.max_path_length, max_steps)
            policy = ENV_POLICY_MAP[task.name]()
            for v in range(min(variations, len(task.variations))):
                env.set_task(task.variations[v])
                resets = np.random.default_rng(meta_episode_seed(seed, task, v))
                episode_returns = []
                for _ in range(episodes):
                    obs, _ = env.reset(seed=int(resets.integers(2**31)))
                    goal = np.asarray(env._get_pos_goal(), np.float32)  # as the evaluation's
                    total = 0.0
                    for _ in range(max_steps):
                        action = np.clip(scripted_action(policy, obs, goal), -1.0, 1.0)
                        obs, reward, *_ = env.step(action.astype(np.float32))
                        total += float(reward)
                        frames += 1
                    episode_returns.append(total)
                returns[(key, task.first_variation_index + v)] = episode_returns
    return frames, time.perf_counter() - start, returns


def parallel_plain_loops(tasks, variations: int, episodes: int, max_steps: int, seed: int,
                         processes: int) -> tuple[int, float, dict]:
    from pipelines.rl.scoring import task_keys

    keyed = list(zip(task_keys(tasks), tasks, strict=True))
    shares = [keyed[i::processes] for i in range(processes)]
    start = time.perf_counter()
    frames, returns, seconds = 0, {}, []
    with ProcessPoolExecutor(processes, mp_context=get_context("spawn")) as pool:
        for f, s, r in pool.map(plain_loop, shares, *([x] * processes for x in (
                variations, episodes, max_steps, seed))):
            frames += f
            returns.update(r)
            seconds.append(s)
    # the static split of tasks leaves one process working alone at the end
    print("plain processes' stepping times: " + ", ".join(f"{x:.1f} s" for x in seconds))
    return frames, time.perf_counter() - start, returns


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", default="ML10")
    parser.add_argument("--variations", type=int, default=50)
    parser.add_argument("--episodes", type=int, default=2, help="n_H")
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--num-envs", type=int, default=30, help="craft evaluate --num-envs")
    parser.add_argument("--per-step", type=int, nargs="*", default=[], metavar="GROUPS",
                        help="also time the same episodes stepped one step(None) per step, as "
                             "a policy's are, with each of these --step-groups")
    parser.add_argument("--out", type=Path, default=Path("runs/scripted-report"))
    args = parser.parse_args()
    from craft_data.benchmarks import load_benchmark
    from craft_data.vector_env import MetaVectorEnv
    from pipelines.rl.evaluate import EvaluateConfig, evaluate
    from pipelines.rl.report import format_report
    from pipelines.rl.rollout import ScriptedActor
    from pipelines.rl.scoring import play_all

    # built before either side is timed (metaworld's benchmark object takes about 8 s; the plain
    # loop gets it from the same cache)
    tasks = load_benchmark(args.benchmark, "all", args.variations, 0)
    shutil.rmtree(args.out, ignore_errors=True)
    config = EvaluateConfig(out=args.out, agent="scripted", benchmark=args.benchmark,
                            split="all", variations=args.variations,
                            episodes_per_meta=args.episodes, max_steps=args.max_steps,
                            workers=args.workers, num_envs=args.num_envs, show_progress=False)
    start = time.perf_counter()
    report = evaluate(config)
    evaluated = time.perf_counter() - start
    per_step = {}
    for groups in args.per_step:  # what evaluate does, its scripted policies acting per step
        start = time.perf_counter()
        with MetaVectorEnv(list(tasks), args.num_envs, args.workers, args.episodes,
                           args.max_steps) as venv:
            play_all(venv, ScriptedActor(in_workers=False), list(tasks), args.variations, 0,
                     step_groups=groups)
        per_step[groups] = time.perf_counter() - start

    frames, plain, plain_returns = parallel_plain_loops(
        list(tasks), args.variations, args.episodes, args.max_steps, 0, args.workers)
    played = [json.loads(line)
              for line in (args.out / "meta_episodes.jsonl").read_text().splitlines()]
    differences = [abs(a - b) / max(1.0, abs(b)) for m in played for a, b in zip(
        m["returns"], plain_returns[(m["task"], m["variation"])], strict=True)]
    # the evaluation sums its float32 rewards, the loop float64 ones
    if len(played) != len(plain_returns) or max(differences) > 1e-5:
        raise SystemExit(f"the plain loop did not play the evaluation's episodes: "
                         f"{len(played)} against {len(plain_returns)} meta-episodes, largest "
                         f"relative return difference {max(differences):.2e}")
    print(f"{args.benchmark}: {len(tasks)} tasks x {args.variations} variations x "
          f"{args.episodes} episodes x {args.max_steps} steps = {frames:,} frames, "
          f"{args.workers} processes, {args.num_envs} envs")
    print(f"plain stepping      {plain:7.1f} s  {frames / plain:8,.0f} frames/s  (the same "
          f"{len(played)} meta-episodes: largest return difference {max(differences):.1e})")
    print(f"craft evaluate      {evaluated:7.1f} s  {frames / evaluated:8,.0f} frames/s  "
          f"evaluate / plain {evaluated / plain:.2f}  (goal <= 1.3)")
    for groups, seconds in per_step.items():
        print(f"per step, {groups} group(s) {seconds:7.1f} s  {frames / seconds:8,.0f} frames/s  "
              f"/ plain {seconds / plain:.2f}")
    print(json.dumps({k: report[k] for k in ("train", "test", "total")}, indent=1))
    print(format_report(report).split("## Success rate")[1][:2000])


if __name__ == "__main__":
    main()
