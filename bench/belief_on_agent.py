"""What a pretrained belief knows of the goal on an *agent's own* meta-episodes, beside what it
knows on the scripted ones it was pretrained like.

    python bench/belief_on_agent.py BELIEF_RUN --agents RUN [RUN ...] [scripted] [random]
        [--benchmark reach-v3] [--split test] [--variations 50] [--episodes-per-meta 3]
        [--max-steps 200] [--positions 2,100,199,200,300,400,599]

A probe on scripted data flatters a belief: scripted arms go straight to their goal, so the
states show it. A policy early in PPO, or one that never learnt to find the goal, plays other
trajectories, and there only the rewards tell. Each agent (a finetune run's policy, with mean
actions, or ``scripted``/``random``) plays one meta-episode of every variation of the split
(the resets seeded as ``craft evaluate`` seeds them); BELIEF_RUN's belief is then probed on
those meta-episodes with ``craft probe``'s figures (cross-validated over variations): the goal
R^2 of mu_p and of [s_p, mu_p], the state alone, and for a goal-supervised belief its own
decoded goal's R^2 and RMS error per coordinate (metres). One row per agent and figure.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from craft_data.benchmarks import load_benchmark
from craft_data.contexts import ContextData
from craft_data.vector_env import Assignment
from craft_model import load_belief
from pipelines.cluster import make_vector_env
from pipelines.probe import probe_beliefs
from pipelines.rl.belief_updates import MetaEpisodeBuffer
from pipelines.rl.checkpoints import load_policy
from pipelines.rl.rollout import PolicyActor, RandomActor, ScriptedActor, play
from pipelines.rl.scoring import meta_episode_seed

FIGURES = ("goal_r2_state", "goal_r2", "goal_r2_joint", "goal_r2_decoded", "goal_error_decoded")


def actor_of(agent: str, device: torch.device):
    if agent == "scripted":
        return ScriptedActor()
    if agent == "random":
        return RandomActor()
    return PolicyActor(*load_policy(Path(agent), device), device)


def meta_episodes(agent: str, args) -> ContextData:
    """One meta-episode per variation of ``args.split`` played by ``agent``, as contexts."""
    tasks = load_benchmark(args.benchmark, args.split, args.variations, 0)
    pairs = [(i, v) for i, task in enumerate(tasks) for v in range(len(task.variations))]
    # one context per variation: each its own group, as the probe's folds hold out variations
    played = MetaEpisodeBuffer(len(pairs), args.episodes_per_meta * args.max_steps,
                               with_actions=False, episode_len=args.max_steps, with_goals=True)
    actor = actor_of(agent, torch.device("cpu"))
    n = min(args.num_envs, len(pairs))
    with make_vector_env(tasks, num_envs=n, workers=1, episodes_per_meta=args.episodes_per_meta,
                         max_steps=args.max_steps, seed=args.seed) as venv:
        for start in range(0, len(pairs), n):
            batch = pairs[start:start + n]
            padded = batch + [batch[-1]] * (n - len(batch))
            rollout = play(venv, actor, [Assignment(i, v, meta_episode_seed(args.seed, tasks[i], v))
                                         for i, v in padded])
            for k in range(len(batch)):
                played.add(rollout.states[:, k], rollout.rewards[:, k], None,
                           rollout.tasks[k], rollout.goals[:, k])
    return played.data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("belief", type=Path, help="a pretrain run (or checkpoint) to probe")
    parser.add_argument("--agents", nargs="+", required=True,
                        help="finetune runs whose policies play, or scripted, random")
    parser.add_argument("--benchmark", default="reach-v3")
    parser.add_argument("--split", default="test")
    parser.add_argument("--variations", type=int, default=50)
    parser.add_argument("--episodes-per-meta", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--num-envs", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="of the resets, as craft evaluate")
    parser.add_argument("--positions", default="2,100,199,200,300,400,599")
    args = parser.parse_args()
    torch.set_num_threads(1)
    positions = [int(p) for p in args.positions.split(",")]
    belief = load_belief(args.belief)
    rows = []
    for agent in args.agents:
        tick = time.perf_counter()
        data = meta_episodes(agent, args)
        result = probe_beliefs(belief, data, positions)
        rows += [(agent, figure, result[figure]) for figure in FIGURES
                 if any(v is not None for v in result[figure].values())]
        print(f"{agent}: {data.num_contexts} meta-episodes played and probed in "
              f"{time.perf_counter() - tick:.0f} s", flush=True)
    print(f"\nbelief {args.belief} on {args.benchmark} {args.split} ({args.variations} "
          f"variations, {args.episodes_per_meta} x {args.max_steps} steps)\n")
    print("| agent | figure | " + " | ".join(f"p = {p}" for p in positions) + " |")
    print("|---|---|" + "---|" * len(positions))
    for agent, figure, values in rows:
        cells = " | ".join("-" if values.get(p) is None else f"{values[p]:.3f}"
                           for p in positions)
        print(f"| {Path(agent).name} | {figure} | {cells} |")


if __name__ == "__main__":
    main()
