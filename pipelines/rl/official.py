"""metaworld's own meta-learning evaluation (``craft evaluate --official``):
``metaworld.evaluation.metalearning_evaluation`` on the test split of metaworld's ML envs, our
actor behind its ``MetaLearningAgent`` protocol."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from craft_data.benchmarks import ACTION_DIM, GOAL_SLICE, STATE_DIM, VARIATIONS_PER_TASK
from pipelines.rl.rollout import Actor, executed_action, torch_threads

# metaworld's envs truncate every episode at their max_path_length, whatever TimeLimit says
METAWORLD_HORIZON = 500
# the belief's reward channel in metaworld's recurrent observations: [obs 39, action 4, r, done]
RECURRENT_REWARD = STATE_DIM + ACTION_DIM


@dataclass
class OfficialScale:
    """``metalearning_evaluation``'s arguments and the vector env's size: ``num_evals``
    evaluations of fresh test variations, each one context of ``adaptation_episodes`` episodes
    and then ``evaluation_episodes`` scored ones that end at success. metaworld's default of 10
    adaptation episodes puts the 3 scored ones at episodes 11-13, past the n_H = 10 a belief
    and policy are trained on; here the default (None) is n_H - ``evaluation_episodes``, so
    that the scored episodes are the trained context's last, and a longer context is refused
    unless ``allow_longer_context``. metaworld spreads ``total_tasks_per_cls`` variations of
    each test task over ``meta_batch_size`` environments and asserts that they divide evenly."""

    num_evals: int = 10
    adaptation_episodes: int | None = None  # None: the trained n_H - evaluation_episodes
    evaluation_episodes: int = 3
    meta_batch_size: int = 20  # environments, a multiple of the number of test tasks
    total_tasks_per_cls: int | None = 40  # metaworld's default 50 does not split over 20 envs
    allow_longer_context: bool = False  # score past the episodes the run was trained on

    def __post_init__(self) -> None:
        for name in ("num_evals", "evaluation_episodes", "meta_batch_size"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"--official-scale {name} must be an integer >= 1, "
                                 f"got {getattr(self, name)!r}")
        if self.adaptation_episodes is not None and (
                not isinstance(self.adaptation_episodes, int) or self.adaptation_episodes < 0):
            raise ValueError(f"--official-scale adaptation_episodes must be an integer >= 0, "
                             f"got {self.adaptation_episodes!r}")
        if self.total_tasks_per_cls is not None and not (
                1 <= self.total_tasks_per_cls <= VARIATIONS_PER_TASK):
            raise ValueError(f"--official-scale total_tasks_per_cls must be in "
                             f"1..{VARIATIONS_PER_TASK}, got {self.total_tasks_per_cls}")

    def within(self, trained_episodes: int) -> None:
        """Set the default adaptation episodes for a run trained on meta-episodes of
        ``trained_episodes`` episodes, and refuse a longer context unless asked."""
        if self.adaptation_episodes is None:
            if trained_episodes < self.evaluation_episodes:
                raise ValueError(f"--official: {self.evaluation_episodes} scored episodes do "
                                 f"not fit in the {trained_episodes} episodes of a trained "
                                 "meta-episode; lower --official-scale evaluation_episodes")
            self.adaptation_episodes = trained_episodes - self.evaluation_episodes
        if self.episodes > trained_episodes and not self.allow_longer_context:
            raise ValueError(f"--official: {self.adaptation_episodes} adaptation + "
                             f"{self.evaluation_episodes} scored episodes are {self.episodes} "
                             f"episodes of one context, more than the {trained_episodes} the "
                             "run was trained on; pass --official-scale "
                             "allow_longer_context=true to score past them")

    @property
    def episodes(self) -> int:
        return self.adaptation_episodes + self.evaluation_episodes

    def scored(self) -> str:
        """Which episodes of each context are scored, as report.md says it."""
        first = self.adaptation_episodes + 1
        return f"episodes {first}-{self.episodes}" if self.evaluation_episodes > 1 \
            else f"episode {first}"

    def context_len(self, max_steps: int) -> int:
        """The most tokens one environment's context reaches: every scored episode can last
        H steps, and the scoring stops once each task has its episodes."""
        return self.episodes * max_steps


class OfficialAdapter:
    """An agent for ``metaworld.evaluation.metalearning_evaluation`` (its ``MetaLearningAgent``
    protocol) around a :class:`PolicyActor` or :class:`RandomActor`.

    metaworld calls ``init`` when it samples new test variations: a new context. It then plays
    ``adaptation_episodes`` (``adapt_action``, ``step``), calls ``adapt``, and scores episodes
    (``eval_action``, and ``reset(dones)`` after every step). The context is kept across all of
    these episode resets, which only mark the next state as an episode's first: the belief adapts
    in context, ``adapt`` has nothing to update. ``evaluation()`` passes no rewards to the agent,
    so the envs are built with metaworld's recurrent observation (``recurrent_info_in_obs``:
    state, previous action, reward, done) and the belief reads the arrival reward from it, in
    adaptation and scoring alike.
    """

    def __init__(self, actor: Actor, num_envs: int, seed: int) -> None:
        self.actor, self.num_envs, self.seed = actor, num_envs, seed
        self.inits = 0
        self.episode_starts = np.ones(num_envs, bool)
        self.executed: np.ndarray | None = None  # the actions of the last step

    def init(self) -> None:
        self.actor.begin(self.num_envs, [self.seed * 1_000_003 + self.inits * self.num_envs + k
                                         for k in range(self.num_envs)])
        self.inits += 1
        self.episode_starts = np.ones(self.num_envs, bool)
        self.executed = None

    def reset(self, env_mask: np.ndarray) -> None:
        self.episode_starts |= np.asarray(env_mask, bool)

    def step(self, timestep) -> None:
        self.episode_starts |= np.logical_or(timestep.terminated, timestep.truncated)

    def adapt(self) -> None:
        pass

    def adapt_action(self, observations: np.ndarray) -> tuple[np.ndarray, dict]:
        return self._act(observations), {}

    def eval_action(self, observations: np.ndarray) -> np.ndarray:
        return self._act(observations)

    def _act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations)
        if observations.shape != (self.num_envs, RECURRENT_REWARD + 2):
            raise RuntimeError(f"expected metaworld's recurrent observations "
                               f"({self.num_envs}, {RECURRENT_REWARD + 2}), got "
                               f"{observations.shape}")
        states = observations[:, :STATE_DIM].astype(np.float32)
        states[:, GOAL_SLICE] = 0.0  # as in training (metaworld's ML envs zero it already)
        rewards = np.where(self.episode_starts, 0.0, observations[:, RECURRENT_REWARD])
        if self.executed is not None:  # the step that led here
            self.actor.observe(rewards, self.episode_starts, self.executed)
        self.episode_starts = np.zeros(self.num_envs, bool)
        self.decision = self.actor.act(states, None)
        self.executed = executed_action(self.decision.action)
        return self.executed.astype(np.float64)


def official_evaluation(actor: Actor, benchmark: str, scale: OfficialScale, max_steps: int,
                        seed: int, workers: int) -> dict:
    """``metalearning_evaluation`` on the test split of metaworld's own ML envs: ``benchmark``
    ML10, ML45 or one task, episodes of at most ``max_steps``, ``workers`` 1 for metaworld's
    sync vector env (else its async one: one process per environment)."""
    import metaworld
    from metaworld.evaluation import metalearning_evaluation

    tick = time.perf_counter()
    envs = metaworld.make_ml_envs(
        benchmark, seed=seed, meta_batch_size=scale.meta_batch_size,
        total_tasks_per_cls=scale.total_tasks_per_cls, split="test",
        vector_strategy="sync" if workers == 1 else "async",
        terminate_on_success=True, task_select="pseudorandom",
        max_episode_steps=max_steps, recurrent_info_in_obs=True,
        normalize_reward_in_recurrent_info=False)
    try:
        with torch_threads(1):
            success, mean_return, per_task = metalearning_evaluation(
                OfficialAdapter(actor, envs.num_envs, seed), envs,
                num_evals=scale.num_evals, adaptation_episodes=scale.adaptation_episodes,
                evaluation_episodes=scale.evaluation_episodes)
    finally:
        envs.close()
    return {"success": float(success), "return": float(mean_return),
            "task_success": {k: float(v) for k, v in sorted(per_task.items())},
            "settings": {**asdict(scale), "max_episode_steps": max_steps, "seed": seed},
            "wall_s": time.perf_counter() - tick}
