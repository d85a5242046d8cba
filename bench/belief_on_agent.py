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

A second table says how mu moves along those meta-episodes, which a probe at fixed positions
cannot see: ``mu_step``, the RMS change of mu from one step to the next inside an episode, in
units of each dimension's std over all contexts and positions (as the policy's running
normaliser scales its input), in episode 1 and over all episodes; and ``lag10 / lag1``, the
mean squared change over 10 steps of episode 1 against that over 1: about 1 where the steps
are noise about a level, 10 for a random walk, 100 for a steady drift.

With ``--smoothing A[,B...]`` a third table gives the same for the moving average that
``craft finetune --ppo belief_smoothing=A`` feeds the policy (b_p = A b_{p-1} + (1 - A) mu_p
over the meta-episode, b_0 = mu_0), beside A = 0 (mu itself): ``mu_step`` in episode 1 and the
goal R^2 of [s_p, b_p] at the positions, the probe's ridge over the same folds. It says how much
steadier the policy's input gets and what that costs in what it knows of the goal.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from craft_data.benchmarks import load_benchmark
from craft_data.contexts import ContextData
from craft_data.vector_env import Assignment
from craft_model import BeliefModel, load_belief
from craft_model.modeling_policy import smoothed_belief
from pipelines.cluster import make_vector_env
from pipelines.probe import DEFAULT_FOLDS, probe_beliefs, read_beliefs
from pipelines.probe_fit import cross_val_r2, grouped_folds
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


def every_mu(belief: BeliefModel, data: ContextData) -> np.ndarray:
    """(C, P, L) mu at every position the shortest context reaches."""
    return read_beliefs(belief, data, range(int(data.context_lengths.min()))).mu


def mu_steps(mu: np.ndarray, episode_len: int) -> dict[str, float]:
    """How far ``mu`` (C, P, L) moves per step (``mu_step``, normalised) and how much of it is
    noise about a level (``lag10 / lag1``); the steps across a reset are left out."""
    length = mu.shape[1]
    flat = mu.reshape(-1, mu.shape[-1])
    z = (mu - flat.mean(0)) / np.maximum(flat.std(0), 1e-8)
    step = np.diff(z, axis=1) ** 2  # (C, P - 1, L): step p -> p + 1
    inside = (np.arange(1, length) % episode_len) != 0
    first = z[:, :episode_len]
    lag1 = (np.diff(first, axis=1) ** 2).mean()
    lag10 = ((first[:, 10:] - first[:, :-10]) ** 2).mean()
    return {"mu_step_episode1": float(np.sqrt(step[:, :episode_len - 1].mean())),
            "mu_step": float(np.sqrt(step[:, inside].mean())),
            "lag10_over_lag1": float(lag10 / lag1)}


def moving_average(mu: np.ndarray, a: float) -> np.ndarray:
    """(C, P, L) what the policy reads with ``belief_smoothing`` a along axis 1, here of mu
    alone."""
    out, b = np.empty_like(mu), None
    for p in range(mu.shape[1]):
        out[:, p] = b = smoothed_belief(b, mu[:, p], a)
    return out


def smoothing_rows(mu: np.ndarray, data: ContextData, positions: list[int], episode_len: int,
                   smoothings: list[float]) -> list[tuple[float, float, dict[int, float | None]]]:
    """(a, mu_step in episode 1, goal R^2 of [s_p, b_p] by position) for a = 0 and each of
    ``smoothings``, over the probe's folds (whole variations held out)."""
    labels = np.unique(np.asarray(data.context_tasks), return_inverse=True)[1]
    fold = grouped_folds(data.context_groups, labels, DEFAULT_FOLDS, 0)
    kept = [p for p in positions if p < mu.shape[1]]
    frames = data.context_starts[:, None] + np.asarray(kept)[None, :]  # (C, P)
    rows = []
    for a in [0.0, *smoothings]:
        smoothed = moving_average(mu, a)
        r2 = {p: cross_val_r2(np.concatenate([data.states[frames[:, i]], smoothed[:, p]], 1),
                              data.goals[frames[:, i]].astype(np.float64), fold)
              for i, p in enumerate(kept)}
        rows.append((a, mu_steps(smoothed, episode_len)["mu_step_episode1"], r2))
    return rows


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
    parser.add_argument("--smoothing", default="",
                        help="comma-separated moving-average coefficients in (0, 1) to compare")
    args = parser.parse_args()
    torch.set_num_threads(1)
    positions = [int(p) for p in args.positions.split(",")]
    smoothings = [float(a) for a in args.smoothing.split(",") if a]
    if not all(0 < a < 1 for a in smoothings):
        parser.error(f"--smoothing coefficients must be in (0, 1), got {args.smoothing}")
    belief = load_belief(args.belief)
    rows, steps, smoothed = [], [], []
    for agent in args.agents:
        tick = time.perf_counter()
        data = meta_episodes(agent, args)
        result = probe_beliefs(belief, data, positions)
        rows += [(agent, figure, result[figure]) for figure in FIGURES
                 if any(v is not None for v in result[figure].values())]
        mu = every_mu(belief, data)
        steps.append((agent, mu_steps(mu, args.max_steps)))
        if smoothings:
            smoothed.append((agent, smoothing_rows(mu, data, positions, args.max_steps,
                                                   smoothings)))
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
    print("\n| agent | mu_step, episode 1 | mu_step, all episodes | lag10 / lag1, episode 1 |")
    print("|---|---|---|---|")
    for agent, moves in steps:
        print(f"| {Path(agent).name} | {moves['mu_step_episode1']:.3f} | {moves['mu_step']:.3f} "
              f"| {moves['lag10_over_lag1']:.1f} |")
    if smoothed:
        print("\n| agent | smoothing | mu_step, episode 1 | "
              + " | ".join(f"[s, b] at p = {p}" for p in positions) + " |")
        print("|---|---|---|" + "---|" * len(positions))
        for agent, table in smoothed:
            for a, step, r2 in table:
                cells = " | ".join("-" if r2.get(p) is None else f"{r2[p]:.3f}"
                                   for p in positions)
                print(f"| {Path(agent).name} | {a:g} | {step:.3f} | {cells} |")


if __name__ == "__main__":
    main()
