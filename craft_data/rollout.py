"""Scripted (or random) meta-episodes on MetaWorld task variations, recorded as arrays.

A meta-episode is ``episodes`` consecutive episodes on one task variation (the paper's
Algorithm 1). Frame t of an episode holds s_t, a_t and what the step returned:
r_{t+1}, done_{t+1}, success_{t+1} (LeRobot's ``next.*`` convention).

The scripted policy is shown the true goal (MetaWorld's ML benchmarks zero it in the
observation, and 6 of the 15 ML-10 policies then fail); the recorded ``observation.state``
always has the goal zeroed, as a meta-RL agent sees it, and the goal goes to its own column.

Reward relabelling (BOReL, Dorfman et al. 2021): a spec may name other variations of its task;
at every step the rollout also asks the env's own reward function what the same step would have
earned had the goal been each of theirs (``next.reward_relabel``), without touching the real
step. A belief trained on those cannot read the goal off where the arm went: only the rewards
tell the relabelled contexts apart.

A third kind of actor, beside the scripted and the random policy, is a trained agent
(``craft collect --policy RUN``): an object with the :class:`StepActor` methods, made by the
pipeline (this package knows nothing of models) and handed to :func:`run_meta_episode`. It
sees what a meta-RL agent sees, the state with the goal zeroed and the rewards; its
meta-episodes are the trajectories of a policy that has to find the goal, where the scripted
arm goes straight to it.
"""

from __future__ import annotations

import warnings
import zlib
from dataclasses import dataclass
from typing import Protocol

import metaworld
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.policies import ENV_POLICY_MAP

from craft_data.benchmarks import ACTION_DIM, GOAL_SLICE, STATE_DIM
from craft_data.staging import stage_meta_episode

POLICIES = ("scripted", "random")


class StepActor(Protocol):
    """A trained agent acting in one meta-episode at a time (``craft collect --policy RUN``)."""

    def begin(self, seed: int) -> None:
        """A new meta-episode; ``seed`` decides whatever the agent draws in it."""

    def act(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Its action (A,) at ``state`` (S,), the goal zeroed, before clipping and noise;
        ``goal`` (3,) is privileged, for an oracle's agent only."""

    def observe(self, reward: float, episode_end: bool, executed: np.ndarray) -> None:
        """What the step gave: the reward of arriving at the next state, whether the episode
        ended with it, and the action as executed."""


@dataclass(frozen=True)
class MetaEpisodeSpec:
    """Everything that decides one meta-episode's frames (and nothing about who runs it)."""

    index: int  # position in the collection's canonical order
    task_name: str
    variation_index: int
    meta_episode: int  # 0.. --meta-episodes-1 within its variation
    task: metaworld.Task
    episodes: int
    max_steps: int
    noise: float
    policy: str
    seed: int
    # (variation_index, task) of other variations of the same task and split whose goals the
    # rewards are relabelled with; empty: no relabelling
    relabels: tuple[tuple[int, metaworld.Task], ...] = ()

    def rng_seed(self) -> np.random.SeedSequence:
        # Keyed by what the meta-episode is, not by its position: adding tasks or variations to a
        # collection leaves the frames of the others unchanged.
        task_key = zlib.crc32(self.task_name.encode())
        return np.random.SeedSequence(self.seed, spawn_key=(task_key, self.variation_index,
                                                            self.meta_episode))


# A separate key for the relabel draw: the rollout's own stream (noise, random actions) must
# not change when relabelling is switched on.
RELABEL_KEY = zlib.crc32(b"relabel")
# and one for what an agent draws (a noisy oracle's goal error)
AGENT_KEY = zlib.crc32(b"agent")


def relabel_draw(seed: int, task_name: str, variation_index: int, meta_episode: int,
                 candidates: list[int], k: int) -> list[int]:
    """``k`` distinct variation indices of ``candidates`` (never ``variation_index``) for one
    meta-episode's relabels, ascending; keyed like :meth:`MetaEpisodeSpec.rng_seed`, so the
    same collection settings always draw the same ones."""
    others = sorted(c for c in candidates if c != variation_index)
    if k > len(others):
        raise ValueError(f"--relabel {k} needs {k} other variations of {task_name}, "
                         f"there are {len(others)}")
    sequence = np.random.SeedSequence(seed, spawn_key=(
        zlib.crc32(task_name.encode()), variation_index, meta_episode, RELABEL_KEY))
    rng = np.random.default_rng(sequence)
    return sorted(int(others[i]) for i in rng.choice(len(others), k, replace=False))


class _EnvCache:
    """One environment per task class per process: construction costs far more than set_task."""

    def __init__(self) -> None:
        self._envs: dict[str, object] = {}
        self._policies: dict[str, object] = {}
        self._goal_envs: dict[str, object] = {}
        self._goals: dict[tuple[str, bytes], np.ndarray] = {}

    def get(self, task_name: str):
        if task_name not in self._envs:
            self._envs[task_name] = ALL_V3_ENVIRONMENTS[task_name]()
            self._policies[task_name] = ENV_POLICY_MAP[task_name]()
        return self._envs[task_name], self._policies[task_name]

    def goal(self, task_name: str, task: metaworld.Task) -> np.ndarray:
        """The goal (``_target_pos``) that a reset of ``task`` gives: MetaWorld freezes each
        variation's random vector, so every reset of it gives the same goal. Found with an env
        of its own, so that the rollout's env is never reset or re-tasked for it."""
        key = (task_name, task.data)  # the variation itself, whatever the benchmark's seed
        if key not in self._goals:
            if task_name not in self._goal_envs:
                self._goal_envs[task_name] = ALL_V3_ENVIRONMENTS[task_name]()
            env = self._goal_envs[task_name]
            env.set_task(task)
            env.reset()
            self._goals[key] = np.array(env._target_pos, np.float64)
        return self._goals[key]


_CACHE = _EnvCache()


def relabelled_rewards(env, obs: np.ndarray, action: np.ndarray,
                       goals: np.ndarray) -> np.ndarray:
    """What the step that just returned ``obs`` after ``action`` would have earned had the goal
    been each row of ``goals`` (K, 3): the env's own ``compute_reward`` (whose first value is
    the reward ``step`` returns, through ``evaluate_state``; the rest of ``evaluate_state`` is
    its info dict, which costs up to 6 times more) with ``_target_pos``, the attribute through
    which the goal enters every v3 reward, set to each goal in turn. Whatever the evaluation
    changes on the env is put back, so the next real step is the one it would have been
    without relabelling."""
    rewards = np.zeros(len(goals), np.float32)
    if env._did_see_sim_exception:  # the real step then earns 0 without asking the reward
        return rewards
    saved = dict(vars(env))  # a reward may cache a margin on first use (bin-picking)
    observation = np.array(obs, np.float64)
    try:
        for j, goal in enumerate(goals):
            env._target_pos = goal.copy()
            if not env._partially_observable:  # a fully observable step shows its goal
                observation[GOAL_SLICE] = goal
            rewards[j] = env.compute_reward(action, observation)[0]
    finally:
        for name in [n for n in vars(env) if n not in saved]:
            delattr(env, name)
        vars(env).update(saved)
    return rewards


def scripted_action(policy, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """What MetaWorld's scripted ``policy`` does in raw observation ``obs`` when shown the
    hidden ``goal`` (the policies read it from the observation's last 3 dims; the envs of the
    ML benchmarks zero them). Unclipped: the caller adds noise, then clips."""
    privileged = np.array(obs, np.float64)
    privileged[GOAL_SLICE] = goal
    return policy.get_action(privileged)


def run_meta_episode(spec: MetaEpisodeSpec, agent: StepActor | None = None
                     ) -> dict[str, np.ndarray]:
    """Run ``spec`` and return its frames as arrays of length episodes x max_steps. A spec whose
    policy is an agent's run (not one of ``POLICIES``) is played by ``agent``: its action at
    every state, plus the spec's noise, clipped.

    Keys: ``observation.state`` (N, 39) float32 with the goal zeroed, ``observation.goal``
    (N, 3), ``action`` (N, 4), ``next.reward`` (N,), ``next.done`` (N,), ``next.success`` (N,),
    ``episode_in_meta`` (N,) and ``frame_index`` (N,); with K ``spec.relabels`` also
    ``next.reward_relabel`` (N, K), ``observation.goal_relabel`` (N, K, 3) (stored flat, K * 3) and
    ``variation_index_relabel`` (N, K).
    """
    # here, not at the top: the environment workers of craft_data.vector_env import this module
    # (scripted_action) and stay free of torch, which lerobot's feature names import
    from craft_data.features import (
        ACTION,
        DONE,
        EPISODE_IN_META,
        OBS_GOAL,
        OBS_GOAL_RELABEL,
        OBS_STATE,
        REWARD,
        REWARD_RELABEL,
        SUCCESS,
        VARIATION_INDEX_RELABEL,
    )

    if spec.policy in POLICIES and agent is not None:
        raise ValueError(f"a {spec.policy} meta-episode is played without an agent")
    if spec.policy not in POLICIES and agent is None:
        raise ValueError(f"policy {spec.policy!r} is an agent's run: pass the agent")
    env, policy = _CACHE.get(spec.task_name)
    env.set_task(spec.task)
    env.max_path_length = max(env.max_path_length, spec.max_steps)
    seeds = spec.rng_seed()
    rng = np.random.default_rng(seeds)
    reset_seeds = seeds.generate_state(spec.episodes)
    if agent is not None:
        # its own stream, so that the noise and the resets are those of any other policy
        agent.begin(int(np.random.SeedSequence(seeds.entropy, spawn_key=(
            *seeds.spawn_key, AGENT_KEY)).generate_state(1)[0]))

    n = spec.episodes * spec.max_steps
    out = {
        OBS_STATE: np.empty((n, STATE_DIM), np.float32),
        OBS_GOAL: np.empty((n, 3), np.float32),
        ACTION: np.empty((n, ACTION_DIM), np.float32),
        REWARD: np.empty(n, np.float32),
        DONE: np.zeros(n, bool),
        SUCCESS: np.empty(n, bool),
        EPISODE_IN_META: np.repeat(np.arange(spec.episodes), spec.max_steps),
        "frame_index": np.tile(np.arange(spec.max_steps), spec.episodes),
    }
    relabel_goals = np.array([_CACHE.goal(spec.task_name, task)
                              for _, task in spec.relabels]).reshape(-1, 3)
    k = len(relabel_goals)
    if k:
        out[REWARD_RELABEL] = np.empty((n, k), np.float32)
        out[OBS_GOAL_RELABEL] = np.tile(relabel_goals.astype(np.float32), (n, 1, 1))
        out[VARIATION_INDEX_RELABEL] = np.tile(
            np.array([v for v, _ in spec.relabels], np.int64), (n, 1))
    with warnings.catch_warnings():
        # MetaWorld's policies warn that their gains exceed the action bounds (the env clips).
        warnings.simplefilter("ignore", UserWarning)
        i = 0
        for episode in range(spec.episodes):
            obs, _ = env.reset(seed=int(reset_seeds[episode]))
            goal = np.asarray(env._get_pos_goal(), np.float32)
            for step in range(spec.max_steps):
                if spec.policy == "random":
                    action = rng.uniform(-1.0, 1.0, ACTION_DIM)
                else:
                    if agent is not None:
                        seen = np.array(obs, np.float32)
                        seen[GOAL_SLICE] = 0.0
                        action = agent.act(seen, goal)
                    else:
                        action = scripted_action(policy, obs, goal)
                    if spec.noise > 0:
                        action = action + rng.normal(0.0, spec.noise, ACTION_DIM)
                action = np.clip(action, -1.0, 1.0).astype(np.float32)
                out[OBS_STATE][i] = obs
                out[OBS_GOAL][i] = goal
                out[ACTION][i] = action
                obs, reward, _terminated, _truncated, info = env.step(action)
                out[REWARD][i] = reward
                if agent is not None:
                    agent.observe(float(reward), step == spec.max_steps - 1, action)
                if k:
                    out[REWARD_RELABEL][i] = relabelled_rewards(env, obs, action, relabel_goals)
                out[SUCCESS][i] = bool(info["success"])
                i += 1
            out[DONE][i - 1] = True
    out[OBS_STATE][:, GOAL_SLICE] = 0.0
    return out


def simulate_and_stage(root, spec: MetaEpisodeSpec, agent: StepActor | None = None) -> int:
    """Worker entry point: run ``spec`` (with ``agent``, see :func:`run_meta_episode`) and stage
    it in the collection at ``root``."""
    stage_meta_episode(root, spec.index, run_meta_episode(spec, agent))
    return spec.index
