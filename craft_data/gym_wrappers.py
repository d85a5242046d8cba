"""Bayes-adaptive meta-episodes as a plain Gymnasium environment, for any RL library.

:class:`MetaEpisode` turns n_H consecutive episodes on one task variation into one Gymnasium
episode, the meta-episode of the paper's Algorithm 1 (and of ``craft collect`` and ``craft
finetune``): at ``reset`` it draws a variation, and when an inner episode ends before the last
one it resets the inner environment itself and carries on, so that an agent's episode (and a
belief's context) spans all n_H of them. Those inner ends are not terminal (terminated and
truncated stay False: the task goes on, and so does the value); the last inner episode's end
truncates the meta-episode (``truncated=True``: a library bootstraps it, as ``craft
finetune`` does). ``info["episode_start"]`` is True where the observation returned starts an
inner episode, which is what a belief needs to know (``pipelines.gym_belief``).

    env = metaworld_meta_env("reach-v3", episodes_per_meta=10)   # ML1, goal hidden
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from craft_data.benchmarks import MULTI_TASK_BENCHMARKS, load_benchmark


class MetaEpisode(gym.Wrapper):
    """n_H consecutive episodes of ``env`` on one task variation, as one episode.

    ``tasks``: the variations to draw from at each ``reset`` (MetaWorld ``Task`` objects, set
    with the environment's ``set_task``; ``options={"task": i}`` picks the i-th); None keeps
    whatever task ``env`` has. Info keys added at every step: ``episode_start`` (the
    observation starts an inner episode), ``episode_in_meta`` (its position, 0..n_H-1),
    ``task_index``; at an inner end also ``final_observation`` and ``final_info`` (Gymnasium's
    autoreset names), the state the ended episode reached and its info.
    """

    def __init__(self, env: gym.Env, episodes_per_meta: int,
                 tasks: Sequence[Any] | None = None) -> None:
        super().__init__(env)
        if episodes_per_meta < 1:
            raise ValueError(f"episodes_per_meta must be at least 1, got {episodes_per_meta}")
        if tasks is not None and len(tasks) == 0:
            raise ValueError("tasks must hold at least one task variation")
        self.episodes_per_meta = episodes_per_meta
        self.tasks = None if tasks is None else list(tasks)
        self.episode = 0
        self.task_index: int | None = None
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        """A new meta-episode: a newly drawn variation (``seed`` seeds the draws and the inner
        environment), its first inner episode."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self.tasks is not None:
            index = (options or {}).get("task")
            self.task_index = int(self._rng.integers(len(self.tasks)) if index is None
                                  else index)
            self.env.unwrapped.set_task(self.tasks[self.task_index])
        self.episode = 0
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, self._info(info, start=True)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if not (terminated or truncated):
            return obs, reward, False, False, self._info(info, start=False)
        self.episode += 1
        if self.episode >= self.episodes_per_meta:  # the meta-episode's end: a truncation
            self.episode -= 1  # the observation still belongs to the last inner episode
            return obs, reward, False, True, self._info(info, start=False)
        final_obs, final_info = obs, info
        obs, reset_info = self.env.reset()  # same variation: n_H episodes of one task
        info = self._info(reset_info, start=True)
        info.update(final_observation=final_obs, final_info=final_info)
        return obs, reward, False, False, info

    def _info(self, info: dict, start: bool) -> dict:
        return {**info, "episode_start": start, "episode_in_meta": self.episode,
                "task_index": self.task_index}


def metaworld_meta_env(task: str, episodes_per_meta: int = 10, max_steps: int = 500,
                       split: str = "train", variations: int = 50,
                       benchmark_seed: int = 0) -> MetaEpisode:
    """A MetaWorld ML1 task (``reach-v3``) as meta-episodes: each ``reset`` draws one of the
    first ``variations`` variations of ``split`` (those of ``craft collect --benchmark TASK
    --seed BENCHMARK_SEED``), then n_H episodes of ``max_steps`` run on it. The observation is
    MetaWorld's 39-d state with the goal hidden (zeroed), as the datasets record it."""
    if task in MULTI_TASK_BENCHMARKS:
        raise ValueError(f"metaworld_meta_env takes one task (ML1), not {task}; build one "
                         "environment per task")
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    tasks = [v for t in load_benchmark(task, split, variations, benchmark_seed)
             for v in t.variations]
    env = ALL_V3_ENVIRONMENTS[task]()
    env.set_task(tasks[0])  # MetaWorld refuses to reset before a task is set
    if not env._partially_observable:  # the ML tasks hide the goal; the datasets do too
        raise ValueError(f"{task}'s variations show the goal; a meta-RL agent must not see it")
    # MetaWorld truncates at its own max_path_length (500); a TimeLimit cuts shorter episodes
    env.max_path_length = max(env.max_path_length, max_steps)
    return MetaEpisode(gym.wrappers.TimeLimit(env, max_steps), episodes_per_meta, tasks)
