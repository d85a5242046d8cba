"""Scoring meta-episodes the way the paper reports them, for ``craft evaluate`` and for
``craft finetune --eval-every``.

For each task and each of its first ``variations`` variations, one meta-episode of n_H
episodes of H steps (:func:`play_all`); each one's resets are seeded by (seed, task,
variation), so the numbers do not depend on which environment plays it. Per task, over its
variations (mean and standard deviation, ddof 0): ``success`` (the share of the meta-episode's
episodes in which ``info["success"]`` was ever 1), ``return`` (the mean episode return),
``final_success`` and ``final_return`` (its last episode), and the paper's S_f - mean S and
R_f - mean R (``final_minus_mean_success``, ``final_minus_mean_return``). The split rows are
means over tasks, as the paper's tables (:func:`summarize`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import torch

from craft_data.benchmarks import TaskVariations
from craft_data.vector_env import Assignment, MetaVectorEnv
from craft_model import BeliefModel
from craft_model.modeling_policy import ActorCritic
from pipelines.progress import FrameProgress
from pipelines.rl.rollout import Actor, PolicyActor, play, torch_threads

METRICS = ("success", "return", "final_success", "final_return", "final_minus_mean_success",
           "final_minus_mean_return")
SEED_STREAM = 11  # keeps evaluation resets apart from training's and collection's draws


@dataclass
class MetaEpisodeResult:
    """One evaluated meta-episode: each episode's return and whether it ever succeeded."""

    task: str  # the report's key of the task (see task_keys)
    split: str
    variation: int
    returns: np.ndarray  # (n_H,)
    successes: np.ndarray  # (n_H,) bool

    def to_json(self) -> dict:
        return {"task": self.task, "split": self.split, "variation": self.variation,
                "returns": [float(r) for r in self.returns],
                "successes": [bool(s) for s in self.successes]}


def task_keys(tasks: list[TaskVariations]) -> list[str]:
    """The report's name of each task: its MetaWorld name, ``name/test`` where one task has
    both splits (ML1 with ``--split all``)."""
    trained = {t.name for t in tasks if t.split == "train"}
    return [f"{t.name}/test" if t.split == "test" and t.name in trained else t.name
            for t in tasks]


def meta_episode_seed(seed: int, task: TaskVariations, variation: int) -> int:
    """The resets' seed of one (task, variation): the same whichever environment plays it."""
    key = zlib.crc32(f"{task.name}/{task.split}".encode())
    sequence = np.random.SeedSequence(seed, spawn_key=(SEED_STREAM, key, variation))
    return int(sequence.generate_state(1)[0])


def play_all(venv: MetaVectorEnv, actor: Actor, tasks: list[TaskVariations],
             variations: int, seed: int, progress: FrameProgress | None = None,
             step_groups: int = 1) -> list[MetaEpisodeResult]:
    """The first ``variations`` variations of every task, ``venv.num_envs`` at a time.

    Environment k plays the k-th contiguous run of the (task, variation) list, so that it
    stays on one task as long as it can: each task an environment meets is a MetaWorld
    environment built in its worker (about 0.15 s), and the results do not depend on which
    environment plays what. Rounds with fewer meta-episodes left than environments fill the
    idle ones with a repeat, left out after. Results come in the order of the list.
    """
    keys = task_keys(tasks)
    pairs = [(i, v) for i, task in enumerate(tasks) for v in range(min(variations,
                                                                         len(task.variations)))]
    N, n_H, H = venv.num_envs, venv.episodes_per_meta, venv.max_steps
    rounds = -(-len(pairs) // N)
    results: list[tuple[int, MetaEpisodeResult]] = []
    for r in range(rounds):
        batch = [j for j in range(r, N * rounds, rounds) if j < len(pairs)]  # env k: k*R + r
        padded = batch + [batch[-1]] * (N - len(batch))
        played = play(venv, actor, [Assignment(pairs[j][0], pairs[j][1],
                                               meta_episode_seed(seed, tasks[pairs[j][0]],
                                                                 pairs[j][1]))
                                    for j in padded], step_groups)
        returns, succeeded = played.episode_returns(n_H)  # (n_H, N)
        for k, j in enumerate(batch):
            i = pairs[j][0]
            results.append((j, MetaEpisodeResult(keys[i], tasks[i].split,
                                                 int(played.variations[k]),
                                                 returns[:, k].copy(), succeeded[:, k].copy())))
        if progress is not None:
            progress.advance(len(batch) * n_H * H)
    return [result for _, result in sorted(results, key=lambda item: item[0])]


def summarize(results: list[MetaEpisodeResult]) -> dict:
    """Per task (mean and std over its variations) and per split (means over tasks).

    Returns ``{"tasks": {task: {"split", "variations", metric, metric_std, ...}}, "train":
    {metric: ..., "tasks": n}, "test": {...}, "total": {...}}`` for the splits present.
    """
    by_task: dict[str, list[MetaEpisodeResult]] = {}
    for r in results:
        by_task.setdefault(r.task, []).append(r)
    tasks = {}
    for name, rows in by_task.items():
        success = np.array([r.successes.mean() for r in rows])
        returns = np.array([r.returns.mean() for r in rows])
        final_success = np.array([float(r.successes[-1]) for r in rows])
        final_return = np.array([r.returns[-1] for r in rows])
        values = {"success": success, "return": returns, "final_success": final_success,
                  "final_return": final_return,
                  "final_minus_mean_success": final_success - success,
                  "final_minus_mean_return": final_return - returns}
        row: dict = {"split": rows[0].split, "variations": len(rows),
                     "episodes": len(rows) * len(rows[0].returns)}
        for metric in METRICS:
            row[metric] = float(values[metric].mean())
            row[f"{metric}_std"] = float(values[metric].std())
        tasks[name] = row
    report: dict = {"tasks": tasks}
    for split in ("train", "test", "total"):
        rows = [row for row in tasks.values() if split in ("total", row["split"])]
        if rows:
            report[split] = {"tasks": len(rows),
                             **{m: float(np.mean([row[m] for row in rows])) for m in METRICS}}
    return report


def evaluate_policy(venv: MetaVectorEnv, tasks: list[TaskVariations], agent: ActorCritic,
                    belief: BeliefModel | None, device: torch.device, variations: int,
                    seed: int, kv_dtype: torch.dtype | None = None, step_groups: int = 1
                    ) -> dict:
    """The evaluation of a policy in training (``craft finetune --eval-every``): per split,
    the means of :func:`summarize` and each task's success and return.

    >>> evaluate_policy(venv, tasks, agent, belief, device, variations=2, seed=10_000)["test"]
    {'tasks': 5, 'success': ..., 'task_success': {...}, 'task_return': {...}}
    """
    was_training = agent.training
    agent.eval()
    try:
        with torch_threads(1):
            results = play_all(venv, PolicyActor(agent, belief, device, kv_dtype), tasks,
                               variations, seed, step_groups=step_groups)
    finally:
        agent.train(was_training)
    summary = summarize(results)
    out = {}
    for split in ("train", "test"):
        if split in summary:
            # within one split a task's MetaWorld name is unambiguous (ML1's "name/test")
            rows = {k.removesuffix("/test"): v for k, v in summary["tasks"].items()
                    if v["split"] == split}
            out[split] = {**summary[split],
                          "task_success": {k: v["success"] for k, v in sorted(rows.items())},
                          "task_return": {k: v["return"] for k, v in sorted(rows.items())}}
    return out
