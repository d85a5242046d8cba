"""Rolling out an actor for one meta-episode per environment: the one way training,
evaluation and plots act in environments.

    actor = PolicyActor(agent, belief, device, sample=True)   # a learner: sampled actions
    rollout = play(venv, actor)                                # (T, N, ...) arrays
    rollout.executed, rollout.logprobs, rollout.bootstrap_value

An :class:`Actor` is ``begin``-ed on new meta-episodes, then at every step ``act``-s on the
states (a :class:`Decision`: the action as chosen, and what PPO keeps of it) and
``observe``-s what the step gave. :func:`play` clips each chosen action to the action space
once, and that executed action is what the environments step with, what the actor's belief
reads as the previous action, and what ``Rollout.executed`` records for the belief's data;
the chosen, unclipped actions stay in ``Rollout.actions`` (PPO's log-probs are of those).

The belief of a :class:`PolicyActor` follows the token alignment of
``craft_model.modeling_belief``: each state is stepped with the reward of arriving in it,
whether it starts an episode, and (models that use them) the action executed before it; the
context is carried across the episode resets of a meta-episode and is new for the next.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from craft_data.benchmarks import ACTION_DIM, GOAL_DIM, STATE_DIM
from craft_data.vector_env import (
    Assignment,
    MetaVectorEnv,
    StepResult,
    pipelined_steps,
    split_groups,
)
from craft_model import BeliefModel
from craft_model.modeling_policy import ActorCritic, smoothed_belief

# dtypes of the keys and values a belief step caches in rollouts (craft_model's
# BeliefModel.start): bfloat16 reads half the bytes of float32 per step on long contexts, its
# beliefs within about 2e-2 of float32's on a trained model (bench/belief_step.py and
# bench/belief_kv_quant.py measure both). Which is faster depends on the machine's attention
# kernel: CRAFT's fused CPU attention reads bfloat16 at half float32's cost, where PyTorch's
# SDPA ran 2-7x slower in bfloat16 on an AVX2 host; "auto" times both where the run runs.
KV_DTYPES = ("auto", "bfloat16", "float32")
# "auto" keeps bfloat16 unless float32 is faster by more than this share: a margin wide enough
# that two starts on one machine, where the dtypes are level (short contexts, small models),
# do not choose differently by the timing's noise, and narrow against a slow bfloat16 kernel
# (2x and more); bfloat16 holds the cache in half the memory
KV_TIE = 0.25
# the numpy stream a noisy oracle's goal errors come from, beside a seed (RandomActor's is 1)
GOAL_NOISE_STREAM = 3


def kv_dtype(name: str, belief: BeliefModel | None = None, rows: int = 1,
             tokens: int = 2) -> torch.dtype | None:
    """The torch dtype of ``--belief-kv-dtype`` ``name`` for ``belief.start``; a ValueError
    for any other name.

    ``auto``: bfloat16 on CUDA; on a CPU the faster of bfloat16 and float32 for ``belief``'s
    step of ``rows`` rows in the middle of a ``tokens``-token context (the mean cost of a
    meta-episode of that length), timed here on one thread as rollouts run it (600 tokens
    took 0.15 s, 5,000 tokens 0.4 s on a 2-core host); None (the model's dtype) without a
    belief that caches keys and values, where there is nothing to choose.

        dtype = kv_dtype("auto", belief, rows=4, tokens=600)
    """
    if name not in KV_DTYPES:
        raise ValueError(f"unknown --belief-kv-dtype {name!r}; valid: {', '.join(KV_DTYPES)}")
    if name != "auto":
        return getattr(torch, name)
    if belief is None or not belief.caches_keys_values:
        return None
    if belief.state_mean.is_cuda:
        return torch.bfloat16
    position = min(tokens, belief.config.max_context_len) // 2
    with torch_threads(1):
        # in turn, so that a change of the machine's load meets both
        seconds = {dtype: [] for dtype in (torch.bfloat16, torch.float32)}
        for _ in range(3):
            for dtype, times in seconds.items():
                times.append(belief.time_step(rows, position, dtype))
    bf16, fp32 = (min(times) for times in seconds.values())
    return torch.float32 if fp32 < (1 - KV_TIE) * bf16 else torch.bfloat16


def kv_dtype_name(dtype: torch.dtype | None) -> str | None:
    """What a run records of the cache dtype it used (None: the model's own)."""
    return None if dtype is None else str(dtype).removeprefix("torch.")


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Rollouts run tiny batches: one thread, so the environment processes keep the cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def executed_action(action: np.ndarray) -> np.ndarray:
    """What an environment executes of a chosen action: clipped to MetaWorld's [-1, 1]."""
    return np.clip(action, -1.0, 1.0).astype(np.float32, copy=False)


class BeliefTracker:
    """A belief's incremental context over a batch of meta-episodes.

        tracker = BeliefTracker(belief, n, device)   # a cleared context: new meta-episodes
        b = tracker.step(states)                     # (n, 2L) (mu, sigma) at these states
        tracker.observe(rewards, episode_ends, executed_actions)
    """

    def __init__(self, belief: BeliefModel, n: int, device: torch.device,
                 kv_dtype: torch.dtype | None = None) -> None:
        self.belief, self.device = belief, device
        self.cache = belief.start(n, kv_dtype=kv_dtype)
        self.arrival = torch.zeros(n, device=device)
        self.reset = torch.ones(n, dtype=torch.bool, device=device)
        self.prev_action = torch.zeros(n, ACTION_DIM, device=device)

    def step(self, states: torch.Tensor) -> torch.Tensor:
        mu, std = self.belief.step(self.cache, states, self.arrival, self.reset,
                                   self.prev_action if self.belief.uses_actions else None)
        return torch.cat([mu, std], dim=-1)

    def observe(self, rewards: np.ndarray, episode_ends: np.ndarray,
                executed: np.ndarray | None) -> None:
        """What the step from the last stepped states gave; ``executed``: the actions as the
        environments executed them (None: unknown, for beliefs that do not read them)."""
        self.arrival = torch.from_numpy(np.asarray(rewards, np.float32)).to(self.device)
        self.reset = torch.from_numpy(np.asarray(episode_ends, bool)).to(self.device)
        if self.belief.uses_actions:
            if executed is None:
                raise ValueError(f"a {self.belief.model_type} belief reads the executed "
                                 "actions, and this actor does not give them")
            self.prev_action = torch.from_numpy(np.asarray(executed, np.float32)
                                                ).to(self.device)


# -- actors --------------------------------------------------------------------------------------

@dataclass
class Decision:
    """One step's choice for a batch of n environments."""

    action: np.ndarray  # (n, A) as chosen: sampled or the mean, not yet clipped
    logprob: np.ndarray | None = None  # (n,) a policy's: the log-prob of ``action``
    value: np.ndarray | None = None  # (n,) a policy's: V(s, b)
    belief: np.ndarray | None = None  # (n, 2L) the (mu, sigma) it acted on


class Actor(Protocol):
    """What plays a batch of meta-episodes. :func:`play` steps groups of environments apart,
    each with a shallow copy of the actor: ``begin`` sets all of a batch's state."""

    def begin(self, n: int, seeds: list[int] | None) -> None:
        """New meta-episodes in ``n`` environments (each one's seed, where assigned)."""

    def act(self, states: np.ndarray, goals: np.ndarray | None) -> Decision | None:
        """The decision at ``states`` (n, S); ``goals`` (n, 3) is privileged, for reference
        agents only (None where unknown). None: each environment's scripted policy acts
        (``step(None)``)."""

    def observe(self, rewards: np.ndarray, episode_ends: np.ndarray,
                executed: np.ndarray | None) -> None:
        """What the step gave: the reward of arriving at the next states, whether they start
        an episode, and the actions executed (None where the scripted policies acted)."""

    def bootstrap(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray | None:
        """A policy's V of the states the meta-episode stopped in (its end is a truncation);
        None for an actor without a critic."""


class PolicyActor:
    """An :class:`ActorCritic` and its belief (stepped once per frame, before acting), frozen:
    with ``sample`` the actions a learner explores with (drawn from the policy), without its
    mean action; either way with their log-probs, values and the truncation's bootstrap value
    (they cost next to nothing beside the step). An oracle's agent (``belief_input`` "goal")
    reads the hidden goal where the belief would go, and needs the goals ``play`` passes; with
    the policy's ``goal_noise`` it reads the goal plus an error drawn once per meta-episode.
    With the policy's ``belief_smoothing`` a, the agent reads the moving average
    b_t = a b_{t-1} + (1 - a) (mu_t, sigma_t) of its meta-episode's beliefs, b_0 the first."""

    def __init__(self, agent: ActorCritic, belief: BeliefModel | None, device: torch.device,
                 kv_dtype: torch.dtype | None = None, sample: bool = False) -> None:
        self.agent, self.belief, self.device = agent, belief, device
        self.kv_dtype, self.sample = kv_dtype, sample
        self.oracle = agent.config.belief_input == "goal"
        if self.oracle and belief is not None:
            raise ValueError("an oracle's agent reads the goal, not a belief: pass no belief")
        self.goal_noise = agent.config.goal_noise
        self.smoothing = agent.config.belief_smoothing
        self.seed_goal_noise(0)

    def seed_goal_noise(self, *key: int) -> None:
        """Where a noisy oracle's goal errors come from on meta-episodes played without
        assigned seeds (training): ``key`` alone decides them, so a run that seeds each
        update's by (seed, update) draws on --resume what it would have drawn uninterrupted.
        Assigned meta-episodes draw theirs from their own seeds."""
        self.noise_rng = np.random.default_rng([*key, GOAL_NOISE_STREAM])

    def begin(self, n: int, seeds: list[int] | None) -> None:
        if self.belief is not None:  # a new context per meta-episode
            self.tracker = BeliefTracker(self.belief, n, self.device, self.kv_dtype)
            self.smoothed: torch.Tensor | None = None
        self.policy = self.agent.rollout_policy()  # the agent as it is now
        if self.goal_noise:  # one error per meta-episode, as a belief's would persist
            if seeds is None:
                error = self.noise_rng.normal(0.0, self.goal_noise, (n, GOAL_DIM))
            else:
                error = np.stack([np.random.default_rng([seed, GOAL_NOISE_STREAM]).normal(
                    0.0, self.goal_noise, GOAL_DIM) for seed in seeds])
            self.goal_error = error.astype(np.float32)

    def _belief(self, s: torch.Tensor, goals: np.ndarray | None) -> torch.Tensor | None:
        if self.oracle:
            if goals is None:
                raise ValueError("an oracle acts on the hidden goal, and none is known here")
            seen = np.ascontiguousarray(goals, np.float32)
            if self.goal_noise:
                seen = seen + self.goal_error
            return torch.from_numpy(seen).to(self.device)
        if self.belief is None:
            return None
        b = self.tracker.step(s)
        if self.smoothing:
            b = self.smoothed = smoothed_belief(self.smoothed, b, self.smoothing)
        return b

    def act(self, states: np.ndarray, goals: np.ndarray | None) -> Decision:
        s = torch.from_numpy(np.ascontiguousarray(states, np.float32)).to(self.device)
        b = self._belief(s, goals)
        action, logprob, value = self.policy.act(s, b, deterministic=not self.sample)
        return Decision(action.cpu().numpy(), logprob.cpu().numpy(), value.cpu().numpy(),
                        None if b is None else b.cpu().numpy())

    def observe(self, rewards: np.ndarray, episode_ends: np.ndarray,
                executed: np.ndarray | None) -> None:
        if self.belief is not None:
            self.tracker.observe(rewards, episode_ends, executed)

    def bootstrap(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        s = torch.from_numpy(np.ascontiguousarray(states, np.float32)).to(self.device)
        if self.belief is not None:  # s_T is no new episode
            self.tracker.reset = torch.zeros_like(self.tracker.reset)
        b = self._belief(s, goals)
        with torch.no_grad():
            return self.agent.value(s, b).cpu().numpy()


class ScriptedActor:
    """MetaWorld's scripted policy of each task, shown the hidden goal (an upper bound). It runs
    beside each environment, in its worker: that is where the goal is, and the policies of all
    environments then run in parallel. With ``in_workers`` (the default) :func:`play` has each
    worker play its whole meta-episodes (``MetaVectorEnv.play_scripted``, one round trip per
    meta-episode); without, one ``step(None)`` per step, as a policy's steps go."""

    def __init__(self, in_workers: bool = True) -> None:
        self.in_workers = in_workers

    def begin(self, n: int, seeds: list[int] | None) -> None:
        pass

    def act(self, states: np.ndarray, goals: np.ndarray | None) -> None:
        return None  # the environments' own scripted policies act

    def observe(self, rewards: np.ndarray, episode_ends: np.ndarray,
                executed: np.ndarray | None) -> None:
        pass

    def bootstrap(self, states: np.ndarray, goals: np.ndarray) -> None:
        return None


class RandomActor:
    """Uniform actions in [-1, 1] (a lower bound), one stream per meta-episode's seed."""

    def begin(self, n: int, seeds: list[int] | None) -> None:
        if seeds is None:
            raise ValueError("the random agent draws each meta-episode's actions from its "
                             "seed: play it on assigned meta-episodes")
        self.rngs = [np.random.default_rng([seed, 1]) for seed in seeds]

    def act(self, states: np.ndarray, goals: np.ndarray | None) -> Decision:
        return Decision(np.stack([rng.uniform(-1.0, 1.0, ACTION_DIM) for rng in self.rngs]
                                 ).astype(np.float32))

    def observe(self, rewards: np.ndarray, episode_ends: np.ndarray,
                executed: np.ndarray | None) -> None:
        pass

    def bootstrap(self, states: np.ndarray, goals: np.ndarray) -> None:
        return None


# -- one meta-episode ----------------------------------------------------------------------------

@dataclass
class Rollout:
    """One meta-episode of N environments, T = n_H x H steps; arrays (T, N, ...). The fields
    after ``variations`` are None where the actor gave none (the scripted policies give no
    actions; only a policy gives log-probs, values and a bootstrap value)."""

    states: np.ndarray  # (T, N, S) s_t, the goal zeroed
    goals: np.ndarray  # (T, N, 3) privileged: for records and probes, never a model input
    rewards: np.ndarray  # (T, N) r_{t+1}
    success: np.ndarray  # (T, N) bool, info["success"] of the step
    episode_end: np.ndarray  # (T, N) bool: the step ended an episode
    tasks: list[str]  # (N,)
    variations: np.ndarray  # (N,)
    actions: np.ndarray | None = None  # (T, N, A) as chosen (sampled: the log-probs' actions)
    executed: np.ndarray | None = None  # (T, N, A) as executed: clipped to [-1, 1]
    logprobs: np.ndarray | None = None  # (T, N)
    values: np.ndarray | None = None  # (T, N)
    beliefs: np.ndarray | None = None  # (T, N, 2L) the (mu, sigma) the policy acted on
    bootstrap_value: np.ndarray | None = None  # (N,) V of the state the meta-episode reached

    @property
    def frames(self) -> int:
        return self.rewards.size

    def episode_returns(self, episodes_per_meta: int) -> tuple[np.ndarray, np.ndarray]:
        """(return, whether it ever succeeded) of every episode, each (n_H, N)."""
        T, N = self.rewards.shape
        H = T // episodes_per_meta
        return (self.rewards.reshape(episodes_per_meta, H, N).sum(1),
                self.success.reshape(episodes_per_meta, H, N).any(1))


def play(venv: MetaVectorEnv, actor: Actor, assignments: list[Assignment] | None = None,
         step_groups: int = 1) -> Rollout:
    """One meta-episode in every environment of ``venv``: on newly drawn variations, or on
    ``assignments`` (one per environment); the environments in ``step_groups`` groups whose
    steps overlap (``craft_data.vector_env.pipelined_steps``), each group with its own copy of
    ``actor`` (and so its own belief context)."""
    N, T = venv.num_envs, venv.episodes_per_meta * venv.max_steps
    obs = venv.reset(assignments)
    tasks, variations = list(venv.tasks), venv.variations.copy()
    if isinstance(actor, ScriptedActor) and actor.in_workers:
        states, rewards, success = venv.play_scripted()
        episode_end = np.zeros((T, N), bool)
        episode_end[venv.max_steps - 1::venv.max_steps] = True
        goals = np.repeat(venv.goals[None], T, axis=0)
        return Rollout(states, goals, rewards, success, episode_end, tasks, variations)
    groups = split_groups(N, step_groups)
    actors = [copy.copy(actor) for _ in groups]
    for a, envs in zip(actors, groups, strict=True):
        a.begin(len(envs), None if assignments is None else [assignments[i].seed for i in envs])
    states = np.empty((T, N, STATE_DIM), np.float32)
    goals = np.empty((T, N, GOAL_DIM), np.float32)
    rewards, success = np.empty((T, N), np.float32), np.empty((T, N), bool)
    episode_end = np.empty((T, N), bool)
    final_obs = np.empty((N, STATE_DIM), np.float32)
    kept: dict[str, np.ndarray] = {}  # what the decisions hold, allocated at the first

    def keep(name: str, t: int, envs: np.ndarray, value: np.ndarray | None) -> None:
        if value is None:
            return
        if name not in kept:
            kept[name] = np.empty((T, N, *value.shape[1:]), value.dtype)
        kept[name][t, envs] = value

    def act(g: int, t: int, group_obs: np.ndarray) -> np.ndarray | None:
        envs = groups[g]
        states[t, envs], goals[t, envs] = group_obs, venv.goals[envs]
        decision = actors[g].act(group_obs, venv.goals[envs])
        if decision is None:
            return None
        executed = executed_action(decision.action)
        keep("actions", t, envs, decision.action)
        keep("executed", t, envs, executed)
        keep("logprobs", t, envs, decision.logprob)
        keep("values", t, envs, decision.value)
        keep("beliefs", t, envs, decision.belief)
        return executed

    def observe(g: int, t: int, step: StepResult) -> None:
        envs = groups[g]
        rewards[t, envs], success[t, envs] = step.reward, step.success
        episode_end[t, envs], final_obs[envs] = step.episode_end, step.final_obs
        executed = kept["executed"][t, envs] if "executed" in kept else None
        actors[g].observe(step.reward, step.episode_end, executed)

    pipelined_steps(venv, T, groups, obs, act, observe)
    bootstrap = [a.bootstrap(final_obs[envs], venv.goals[envs])
                 for a, envs in zip(actors, groups, strict=True)]
    bootstrap_value = None
    if all(b is not None for b in bootstrap):
        bootstrap_value = np.empty(N, np.float32)
        for b, envs in zip(bootstrap, groups, strict=True):
            bootstrap_value[envs] = b
    return Rollout(states, goals, rewards, success, episode_end, tasks, variations,
                   bootstrap_value=bootstrap_value, **kept)
