"""``craft evaluate``: score a run, or a reference agent, the way the paper reports it.

For each task of the split and each of its first ``variations`` variations, one meta-episode of
n_H episodes of H steps: the belief accumulates over the whole meta-episode (one context,
carried across the episode resets, new for the next meta-episode), the policy acts with its
mean action, nothing learns. Meta-episodes run ``num_envs`` at a time in worker processes
(:class:`MetaVectorEnv` with explicit assignments); each one's resets are seeded by (seed,
task, variation), so the numbers do not depend on ``num_envs`` or ``workers``.

Per task, over its variations (mean and standard deviation, ddof 0): ``success`` (the share of
the meta-episode's episodes in which ``info["success"]`` was ever 1), ``return`` (the mean
episode return), ``final_success`` and ``final_return`` (its last episode), and the paper's
S_f - mean S and R_f - mean R (``final_minus_mean_success``, ``final_minus_mean_return``).
The split rows ("Train Avg.", ...) are means over tasks, as the paper's tables.

Three agents through the same code: ``policy`` (a ``craft finetune`` run), ``scripted``
(MetaWorld's scripted policies shown the hidden goal: an upper bound) and ``random`` (uniform
actions: a lower bound). ``official`` also runs ``metaworld.evaluation.metalearning_evaluation``
on the test split through :class:`OfficialAdapter`.

    from pipelines.evaluate import EvaluateConfig, evaluate
    report = evaluate(EvaluateConfig(out="runs/ft/eval", run="runs/ft", variations=5))
    report["test"]["success"], report["tasks"]["reach-v3"]["return_std"]

REPORT_DIR gets ``report.json``, ``report.md`` (the paper's two tables with its CRAFT column
beside this run's), ``meta_episodes.jsonl`` (every meta-episode's per-episode returns and
successes) and ``config.json``.
"""

from __future__ import annotations

import copy
import json
import os
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from craft_data.benchmarks import (
    MULTI_TASK_BENCHMARKS,
    VARIATIONS_PER_TASK,
    TaskVariations,
    load_benchmark,
    validate_benchmark,
)
from craft_data.rollout import ACTION_DIM, GOAL_SLICE, STATE_DIM
from craft_data.vector_env import (
    Assignment,
    MetaVectorEnv,
    StepResult,
    pipelined_steps,
    split_groups,
)
from craft_model import BeliefModel
from craft_model.modeling_policy import ActorCritic
from pipelines.cluster import check_backend, make_vector_env
from pipelines.finetune import (
    POLICY_CONFIG,
    POLICY_WEIGHTS,
    TRAINER_STATE,
    BeliefTracker,
    kv_dtype,
    load_policy,
    torch_threads,
)
from pipelines.output_lock import locks_output
from pipelines.pretrain import resolve_device
from pipelines.progress import FrameProgress
from pipelines.run_dir import last_checkpoint, write_json
from pipelines.seen_tasks import UNKNOWN, check_held_out, checkpoint_record
from pipelines.tracking import log_report, require_wandb

AGENTS = ("policy", "scripted", "random")
METRICS = ("success", "return", "final_success", "final_return", "final_minus_mean_success",
           "final_minus_mean_return")
SEED_STREAM = 11  # keeps evaluation resets apart from training's and collection's draws
# metaworld's envs truncate every episode at their max_path_length, whatever TimeLimit says
METAWORLD_HORIZON = 500
# the belief's reward channel in metaworld's recurrent observations: [obs 39, action 4, r, done]
RECURRENT_REWARD = STATE_DIM + ACTION_DIM


@dataclass
class OfficialScale:
    """``metalearning_evaluation``'s arguments (its defaults: 10 evaluations of fresh test
    variations, 10 adaptation episodes, then 3 scored episodes that end at success) and the
    vector env's size. metaworld spreads ``total_tasks_per_cls`` variations of each test task
    over ``meta_batch_size`` environments and asserts that they divide evenly."""

    num_evals: int = 10
    adaptation_episodes: int = 10
    evaluation_episodes: int = 3
    meta_batch_size: int = 20  # environments, a multiple of the number of test tasks
    total_tasks_per_cls: int | None = 40  # metaworld's default 50 does not split over 20 envs

    def __post_init__(self) -> None:
        for name in ("num_evals", "adaptation_episodes", "evaluation_episodes",
                     "meta_batch_size"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"--official-scale {name} must be an integer >= 1, "
                                 f"got {getattr(self, name)!r}")
        if self.total_tasks_per_cls is not None and not (
                1 <= self.total_tasks_per_cls <= VARIATIONS_PER_TASK):
            raise ValueError(f"--official-scale total_tasks_per_cls must be in "
                             f"1..{VARIATIONS_PER_TASK}, got {self.total_tasks_per_cls}")

    def context_len(self, max_steps: int) -> int:
        """The most tokens one environment's context reaches: every scored episode can last
        H steps, and the scoring stops once each task has its episodes."""
        return (self.adaptation_episodes + self.evaluation_episodes) * max_steps


@dataclass
class EvaluateConfig:
    out: Path  # REPORT_DIR, new or empty
    run: Path | None = None  # a craft finetune run (agent "policy"); none with scripted/random
    agent: str = "policy"  # policy, scripted or random
    benchmark: str | None = None  # ML10, ML45, MT50, task names joined by ","; None: the run's
    split: str = "all"
    variations: int = 50  # the first N variations of each task
    episodes_per_meta: int | None = None  # n_H; None: the run's (10 without a run)
    max_steps: int | None = None  # H; None: the run's (500 without a run)
    benchmark_seed: int | None = None  # decides the variations; None: the run's (0 without)
    seed: int = 0  # the resets of every meta-episode, the random agent's actions
    num_envs: int = 30  # meta-episodes played at once (more: fewer round trips per frame)
    workers: int = 0  # environment processes; 0: one per core
    step_groups: int = 1  # groups of environments whose steps overlap (1: lockstep)
    backend: str = "local"  # environment workers: local processes, or ray actors
    ray_address: str | None = None  # ray: auto, HOST:PORT, or None (a local instance)
    device: str = "auto"
    belief_kv_dtype: str = "bfloat16"  # the belief step's cache: bfloat16 or float32
    official: bool = False
    official_scale: OfficialScale = field(default_factory=OfficialScale)
    wandb: bool = False  # also log the report's figures to Weights & Biases
    allow_seen_tasks: bool = False  # score test tasks the run's belief was trained on
    show_progress: bool = True
    run_config: dict = field(default_factory=dict, repr=False)  # RUN/config.json, read here

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if isinstance(self.official_scale, dict):
            try:
                self.official_scale = OfficialScale(**self.official_scale)
            except TypeError as e:
                raise ValueError(f"invalid --official-scale: {e}") from None
        if self.agent not in AGENTS:
            raise ValueError(f"unknown --agent {self.agent!r}; valid: {', '.join(AGENTS)}")
        if self.agent == "policy":
            if self.run is None:
                raise ValueError("craft evaluate needs a RUN (a craft finetune run directory), "
                                 "or --agent scripted|random for a reference row")
            self.run = Path(self.run)
            self.run_config = check_run(self.run)
        elif self.run is not None:
            raise ValueError(f"--agent {self.agent} plays without a trained policy: drop RUN "
                             f"({self.run}), or drop --agent to evaluate the run")
        defaults = {"benchmark": "ML10", "episodes_per_meta": 10, "max_steps": 500,
                    "benchmark_seed": 0}
        for name, default in defaults.items():
            if getattr(self, name) is None:
                setattr(self, name, self.run_config.get(name, default))
        for name in self.benchmark_names():
            validate_benchmark(name, self.split)
        if len(self.benchmark_names()) > 1 and any(
                n in MULTI_TASK_BENCHMARKS for n in self.benchmark_names()):
            raise ValueError("a comma-separated --benchmark takes task names only, "
                             f"got {self.benchmark!r}")
        if not 1 <= self.variations <= VARIATIONS_PER_TASK:
            raise ValueError(f"--variations must be in 1..{VARIATIONS_PER_TASK}, "
                             f"got {self.variations}")
        for name in ("episodes_per_meta", "max_steps", "num_envs", "step_groups"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, "
                                 f"got {getattr(self, name)}")
        if self.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {self.workers}")
        check_backend(self.backend, self.ray_address)
        if self.official:
            self._check_official()
        if self.run is not None:
            check_context(self.run, self.episodes_per_meta * self.max_steps, "a meta-episode")
            if self.official:
                check_context(self.run, self.official_scale.context_len(self.max_steps),
                              "the official evaluation's context (adaptation + scored "
                              "episodes)")
        if self.out.exists() and (not self.out.is_dir() or any(self.out.iterdir())):
            raise ValueError(f"--out {self.out} exists and is not empty; choose a new "
                             "REPORT_DIR")
        resolve_device(self.device)
        kv_dtype(self.belief_kv_dtype)
        if self.wandb:
            require_wandb()

    def _check_official(self) -> None:
        names = self.benchmark_names()
        if len(names) > 1 or names[0] == "MT50":
            raise ValueError("--official runs metaworld's meta-learning evaluation on a test "
                             "split: it takes ML10, ML45 or one task (ML1), "
                             f"not {self.benchmark!r}")
        if self.agent == "scripted":
            raise ValueError("--official cannot score --agent scripted: the scripted policies "
                             "need the hidden goal, which metaworld's evaluation envs do not "
                             "show")
        if self.max_steps > METAWORLD_HORIZON:
            raise ValueError(f"--official: metaworld's envs end every episode at "
                             f"{METAWORLD_HORIZON} steps; --max-steps {self.max_steps} is more")

    def benchmark_names(self) -> list[str]:
        return [n.strip() for n in self.benchmark.split(",")]

    @property
    def env_workers(self) -> int:
        return min(self.workers or os.cpu_count() or 1, self.num_envs)

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("show_progress")
        d.pop("run_config")
        d["out"] = str(self.out)
        d["run"] = None if self.run is None else str(self.run)
        if not self.official:
            d.pop("official_scale")
        return d


# -- the run ------------------------------------------------------------------------------------

def check_run(run: Path) -> dict:
    """RUN/config.json, once RUN is known to hold a policy that reads MetaWorld's observations.

    Reads JSON only (no weights), so that every refusal comes before an environment starts.
    """
    if not run.is_dir():
        raise ValueError(f"RUN {run} is not a directory")
    checkpoint = last_checkpoint(run)
    if checkpoint is None:
        raise ValueError(f"{run} has no checkpoint (checkpoints/last): nothing to evaluate yet")
    if not (checkpoint / POLICY_WEIGHTS).is_file() or not (checkpoint / POLICY_CONFIG).is_file():
        raise ValueError(f"{checkpoint} holds no policy ({POLICY_WEIGHTS}, {POLICY_CONFIG}): "
                         "craft evaluate scores craft finetune runs, not pretraining runs")
    try:
        policy = json.loads((checkpoint / POLICY_CONFIG).read_text())
        config = json.loads((run / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{run}: unreadable run files: {e}") from None
    if policy.get("state_dim") != STATE_DIM:
        raise ValueError(f"{run}'s policy reads {policy.get('state_dim')}-d observations; "
                         f"MetaWorld observations are {STATE_DIM}-d")
    if policy.get("action_dim") != ACTION_DIM:
        raise ValueError(f"{run}'s policy gives {policy.get('action_dim')}-d actions; "
                         f"MetaWorld actions are {ACTION_DIM}-d")
    if policy.get("belief_dim", 0):
        belief = _belief_meta(checkpoint)
        if belief.get("state_dim") != STATE_DIM:
            raise ValueError(f"{run}'s belief reads {belief.get('state_dim')}-d states; "
                             f"MetaWorld observations are {STATE_DIM}-d")
    return config


def _belief_meta(checkpoint: Path) -> dict:
    path = checkpoint / "config.json"
    if not path.is_file():
        raise ValueError(f"{checkpoint}: the policy takes a belief, but the checkpoint holds "
                         "none (config.json, model.safetensors)")
    try:
        return json.loads(path.read_text())["config"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a belief checkpoint config: {e}") from None


def check_context(run: Path, tokens: int, what: str) -> None:
    checkpoint = last_checkpoint(run)
    policy = json.loads((checkpoint / POLICY_CONFIG).read_text())
    if policy.get("belief_dim", 0):
        limit = _belief_meta(checkpoint).get("max_context_len", 0)
        if tokens > limit:
            raise ValueError(f"{what} is {tokens} tokens, more than {run}'s belief reads "
                             f"(max_context_len {limit})")


# -- agents -------------------------------------------------------------------------------------

class Actor(Protocol):
    """What plays a batch of meta-episodes: ``begin`` new ones, then, each step, ``act`` on the
    states and ``observe`` what the step gave (the reward of arriving at the next state and
    whether it starts an episode). ``act`` returning None lets each environment's scripted
    policy act (``MetaVectorEnv.step(None)``). :func:`play` steps groups of environments apart,
    each with a shallow copy of the actor: ``begin`` sets all of a batch's state."""

    def begin(self, seeds: list[int]) -> None: ...

    def act(self, states: np.ndarray, goals: np.ndarray | None, tasks: list[str]
            ) -> np.ndarray | None: ...

    def observe(self, rewards: np.ndarray, episode_starts: np.ndarray) -> None: ...


class PolicyActor:
    """A trained policy and its belief, frozen: mean actions, the belief stepped once per frame
    before acting (the alignment of ``craft_model.modeling_belief``)."""

    def __init__(self, agent: ActorCritic, belief: BeliefModel | None,
                 device: torch.device, kv_dtype: torch.dtype | None = None) -> None:
        self.agent, self.belief, self.device = agent, belief, device
        self.kv_dtype = kv_dtype  # of the belief step's cache (finetune's --belief-kv-dtype)
        self.last_belief: np.ndarray | None = None  # (N, 2L) the belief of the last act

    def begin(self, seeds: list[int]) -> None:
        if self.belief is not None:  # a new context per meta-episode
            self.tracker = BeliefTracker(self.belief, len(seeds), self.device, self.kv_dtype)
        self.executed = torch.zeros(len(seeds), ACTION_DIM, device=self.device)
        self.policy = self.agent.rollout_policy()  # the agent as it is now

    def act(self, states: np.ndarray, goals: np.ndarray | None, tasks: list[str]
            ) -> np.ndarray:
        s = torch.from_numpy(np.ascontiguousarray(states, np.float32)).to(self.device)
        b = None
        if self.belief is not None:
            b = self.tracker.step(s)
            self.last_belief = b.cpu().numpy()
        action, _, _ = self.policy.act(s, b, deterministic=True)
        self.executed = action.clamp(-1.0, 1.0)  # what the environment executes
        return self.executed.cpu().numpy()

    def observe(self, rewards: np.ndarray, episode_starts: np.ndarray) -> None:
        if self.belief is not None:
            self.tracker.observe(rewards, episode_starts, self.executed)


class ScriptedActor:
    """MetaWorld's scripted policy of each task, shown the hidden goal (an upper bound). It runs
    beside each environment, in its worker: that is where the goal is, and the policies of all
    environments then run in parallel. With ``in_workers`` (the default) :func:`play` has each
    worker play its whole meta-episodes (``MetaVectorEnv.play_scripted``, one round trip per
    meta-episode); without, one ``step(None)`` per step, as a policy's steps go."""

    def __init__(self, in_workers: bool = True) -> None:
        self.in_workers = in_workers

    def begin(self, seeds: list[int]) -> None:
        pass

    def act(self, states: np.ndarray, goals: np.ndarray | None, tasks: list[str]) -> None:
        return None  # the environments' own scripted policies act

    def observe(self, rewards: np.ndarray, episode_starts: np.ndarray) -> None:
        pass


class RandomActor:
    """Uniform actions in [-1, 1] (a lower bound), one stream per meta-episode's seed."""

    def begin(self, seeds: list[int]) -> None:
        self.rngs = [np.random.default_rng([seed, 1]) for seed in seeds]

    def act(self, states: np.ndarray, goals: np.ndarray | None, tasks: list[str]
            ) -> np.ndarray:
        return np.stack([rng.uniform(-1.0, 1.0, ACTION_DIM) for rng in self.rngs]
                        ).astype(np.float32)

    def observe(self, rewards: np.ndarray, episode_starts: np.ndarray) -> None:
        pass


def make_actor(config: EvaluateConfig, device: torch.device) -> Actor:
    if config.agent == "scripted":
        return ScriptedActor()
    if config.agent == "random":
        return RandomActor()
    return PolicyActor(*load_policy(config.run, device), device,
                       kv_dtype(config.belief_kv_dtype))


# -- playing meta-episodes ----------------------------------------------------------------------

@dataclass
class Played:
    """A batch of N meta-episodes of T = n_H x H steps; arrays (T, N, ...)."""

    states: np.ndarray  # (T, N, S) s_t, goal zeroed
    rewards: np.ndarray  # (T, N) r_{t+1}
    success: np.ndarray  # (T, N) bool, info["success"] of the step
    beliefs: np.ndarray | None  # (T, N, 2L) the belief acted on (policy with a belief only)
    tasks: list[str]
    variations: np.ndarray  # (N,)


def play(venv: MetaVectorEnv, actor: Actor, assignments: list[Assignment],
         step_groups: int = 1) -> Played:
    """One meta-episode in every environment of ``venv``, on the assigned variations, the
    environments in ``step_groups`` groups whose steps overlap (``pipelined_steps``)."""
    N, T = venv.num_envs, venv.episodes_per_meta * venv.max_steps
    obs = venv.reset(assignments)
    tasks, variations = list(venv.tasks), venv.variations.copy()
    if isinstance(actor, ScriptedActor) and actor.in_workers:
        states, rewards, success = venv.play_scripted()
        return Played(states, rewards, success, None, tasks, variations)
    groups = split_groups(N, step_groups)
    actors = [copy.copy(actor) for _ in groups]
    for a, envs in zip(actors, groups, strict=True):
        a.begin([assignments[i].seed for i in envs])
    states = np.empty((T, N, STATE_DIM), np.float32)
    rewards, success = np.empty((T, N), np.float32), np.empty((T, N), bool)
    beliefs = None

    def act(g: int, t: int, group_obs: np.ndarray) -> np.ndarray | None:
        nonlocal beliefs
        envs = groups[g]
        actions = actors[g].act(group_obs, venv.goals[envs], [tasks[i] for i in envs])
        if getattr(actors[g], "last_belief", None) is not None:
            if beliefs is None:
                beliefs = np.empty((T, N, actors[g].last_belief.shape[-1]), np.float32)
            beliefs[t, envs] = actors[g].last_belief
        states[t, envs] = group_obs
        return actions

    def observe(g: int, t: int, step: StepResult) -> None:
        rewards[t, groups[g]], success[t, groups[g]] = step.reward, step.success
        actors[g].observe(step.reward, step.episode_end)

    pipelined_steps(venv, T, groups, obs, act, observe)
    return Played(states, rewards, success, beliefs, tasks, variations)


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
        returns = played.rewards.reshape(n_H, H, N).sum(1)  # (n_H, N)
        succeeded = played.success.reshape(n_H, H, N).any(1)
        for k, j in enumerate(batch):
            i = pairs[j][0]
            results.append((j, MetaEpisodeResult(keys[i], tasks[i].split,
                                                 int(played.variations[k]),
                                                 returns[:, k].copy(), succeeded[:, k].copy())))
        if progress is not None:
            progress.advance(len(batch) * n_H * H)
    return [result for _, result in sorted(results, key=lambda item: item[0])]


# -- metrics ------------------------------------------------------------------------------------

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


# -- metaworld's own evaluation -----------------------------------------------------------------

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

    def init(self) -> None:
        self.actor.begin([self.seed * 1_000_003 + self.inits * self.num_envs + k
                          for k in range(self.num_envs)])
        self.inits += 1
        self.episode_starts = np.ones(self.num_envs, bool)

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
        self.actor.observe(rewards, self.episode_starts)
        self.episode_starts = np.zeros(self.num_envs, bool)
        return self.actor.act(states, None, []).astype(np.float64)


def official_evaluation(config: EvaluateConfig, actor: Actor) -> dict:
    """``metalearning_evaluation`` on the test split of metaworld's own ML envs."""
    import metaworld
    from metaworld.evaluation import metalearning_evaluation

    scale = config.official_scale
    tick = time.perf_counter()
    envs = metaworld.make_ml_envs(
        config.benchmark, seed=config.seed, meta_batch_size=scale.meta_batch_size,
        total_tasks_per_cls=scale.total_tasks_per_cls, split="test",
        # metaworld's async vector env is one process per environment
        vector_strategy="sync" if config.env_workers == 1 else "async",
        terminate_on_success=True, task_select="pseudorandom",
        max_episode_steps=config.max_steps, recurrent_info_in_obs=True,
        normalize_reward_in_recurrent_info=False)
    try:
        with torch_threads(1):
            success, mean_return, per_task = metalearning_evaluation(
                OfficialAdapter(actor, envs.num_envs, config.seed), envs,
                num_evals=scale.num_evals, adaptation_episodes=scale.adaptation_episodes,
                evaluation_episodes=scale.evaluation_episodes)
    finally:
        envs.close()
    return {"success": float(success), "return": float(mean_return),
            "task_success": {k: float(v) for k, v in sorted(per_task.items())},
            "settings": {**asdict(scale), "max_episode_steps": config.max_steps,
                         "seed": config.seed},
            "wall_s": time.perf_counter() - tick}


# -- the command --------------------------------------------------------------------------------

def load_tasks(config: EvaluateConfig) -> list[TaskVariations]:
    tasks: list[TaskVariations] = []
    for name in config.benchmark_names():
        tasks += load_benchmark(name, config.split, config.variations, config.benchmark_seed)
    return tasks


@locks_output
def evaluate(config: EvaluateConfig) -> dict:
    """Play every (task, variation), write REPORT_DIR's files, return the report."""
    device = resolve_device(config.device)
    actor = make_actor(config, device)  # loads the weights: a bad checkpoint fails here
    tasks = load_tasks(config)
    held_out = check_belief_held_out(config, tasks)
    out = config.out
    pairs = sum(min(config.variations, len(t.variations)) for t in tasks)
    frames = pairs * config.episodes_per_meta * config.max_steps
    num_envs = min(config.num_envs, pairs)
    tick = time.perf_counter()
    with make_vector_env(tasks, num_envs, min(config.env_workers, num_envs),
                         config.episodes_per_meta, config.max_steps, config.seed,
                         config.backend, config.ray_address) as venv:
        # REPORT_DIR only once the environments run: one that cannot start leaves nothing
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "config.json", {**config.to_json(), "device": str(device),
                                         "tasks": task_keys(tasks)})
        with FrameProgress(frames, 0, config.episodes_per_meta, config.show_progress,
                           "evaluate") as bar, torch_threads(1):
            results = play_all(venv, actor, tasks, config.variations, config.seed, bar,
                               config.step_groups)
    wall = time.perf_counter() - tick
    report = summarize(results)
    report["config"] = {**config.to_json(), "device": str(device), **checkpoint_info(config)}
    report["timing"] = {"frames": frames, "wall_s": wall, "frames_per_s": frames / wall}
    if held_out is not None:
        report["held_out"] = held_out
    if config.official:
        report["official"] = official_evaluation(config, actor)
    with (out / "meta_episodes.jsonl").open("w") as f:
        for r in results:
            f.write(json.dumps(r.to_json()) + "\n")
    write_json(out / "report.json", report)
    (out / "report.md").write_text(format_report(report))
    if config.wandb:
        log_report(out, report)
    return report


def check_belief_held_out(config: EvaluateConfig, tasks: list[TaskVariations]) -> dict | None:
    """Refuse test tasks the run's belief was trained on (``pipelines.seen_tasks``), unless
    ``--allow-seen-tasks``; None for an agent without a belief."""
    if config.run is None:
        return None
    checkpoint = last_checkpoint(config.run)
    if not json.loads((checkpoint / POLICY_CONFIG).read_text()).get("belief_dim", 0):
        return None
    return check_held_out(checkpoint_record(checkpoint), tasks, config.allow_seen_tasks,
                          "craft evaluate")


def checkpoint_info(config: EvaluateConfig) -> dict:
    """Which checkpoint was scored, and after how many training frames."""
    if config.run is None:
        return {}
    checkpoint = last_checkpoint(config.run)
    info: dict = {"checkpoint": checkpoint.name}
    if (checkpoint / TRAINER_STATE).is_file():
        state = torch.load(checkpoint / TRAINER_STATE, map_location="cpu", weights_only=True)
        info["trained_frames"] = int(state["frames"])
    return info


# -- report.md ----------------------------------------------------------------------------------

# The paper's CRAFT column, copied from its tables tab:meta-return and tab:meta-success
# (the ML-10 results; "±" as printed there). The test rows follow the paper's midrule.
PAPER_TASK_NAMES = {
    "reach-v3": "Reach", "push-v3": "Push", "pick-place-v3": "Pick-Place",
    "door-open-v3": "Door Open", "drawer-close-v3": "Drawer Close",
    "button-press-topdown-v3": "Button Press Topdown", "peg-insert-side-v3": "Peg Insert Side",
    "window-open-v3": "Window Open", "sweep-v3": "Sweep", "basketball-v3": "Basketball",
    "drawer-open-v3": "Drawer Open", "door-close-v3": "Door Close",
    "shelf-place-v3": "Shelf Place", "sweep-into-v3": "Sweep Into", "lever-pull-v3": "Lever Pull",
}
PAPER_CRAFT_RETURN = {
    "reach-v3": "3696.9 ± 136.0", "push-v3": "3000.2 ± 833.0",
    "pick-place-v3": "1528.7 ± 434.0", "door-open-v3": "3705.0 ± 770.4",
    "drawer-close-v3": "4734.1 ± 97.0", "button-press-topdown-v3": "2977.0 ± 620.2",
    "peg-insert-side-v3": "2455.5 ± 722.4", "window-open-v3": "3692.2 ± 833.5",
    "sweep-v3": "3332.7 ± 921.4", "basketball-v3": "2545.5 ± 781.8",
    "drawer-open-v3": "2143.4 ± 313.3", "door-close-v3": "791.0 ± 359.2",
    "shelf-place-v3": "409.9 ± 123.3", "sweep-into-v3": "893.2 ± 324.3",
    "lever-pull-v3": "346.7 ± 39.0",
    "train": "3166.8", "test": "916.82", "total": "2416.8",
}
PAPER_CRAFT_SUCCESS = {
    "reach-v3": "0.401 ± 0.073", "push-v3": "0.555 ± 0.158", "pick-place-v3": "0.394 ± 0.116",
    "door-open-v3": "0.798 ± 0.223", "drawer-close-v3": "1.000 ± 0.000",
    "button-press-topdown-v3": "0.918 ± 0.089", "peg-insert-side-v3": "0.530 ± 0.171",
    "window-open-v3": "0.821 ± 0.194", "sweep-v3": "0.774 ± 0.217",
    "basketball-v3": "0.664 ± 0.196",
    "drawer-open-v3": "0.428 ± 0.203", "door-close-v3": "0.200 ± 0.133",
    "shelf-place-v3": "0.007 ± 0.007", "sweep-into-v3": "0.303 ± 0.134",
    "lever-pull-v3": "0.007 ± 0.007",
    "train": "0.690", "test": "0.190", "total": "0.520",
}
AVERAGE_ROWS = {"train": "Train Avg.", "test": "Test Avg.", "total": "Total Avg."}


def _subject(config: dict) -> str:
    if config["agent"] == "policy":
        return f"`{config['run']}` ({config.get('checkpoint', 'checkpoints/last')})"
    return {"scripted": "scripted policies shown the hidden goal (upper bound)",
            "random": "uniform random actions (lower bound)"}[config["agent"]]


def _table(report: dict, metric: str, paper: dict[str, str], digits: int) -> list[str]:
    paper_column = report["config"]["benchmark"] == "ML10"
    head = "| Task | this evaluation |" + (" CRAFT, the paper's figures |" if paper_column else "")
    lines = [head, "|---|---|" + ("---|" if paper_column else "")]

    def cell(row: dict, with_std: bool) -> str:
        text = f"{row[metric]:.{digits}f}"
        return f"{text} ± {row[f'{metric}_std']:.{digits}f}" if with_std else text

    for split in ("train", "test"):
        rows = [(k, v) for k, v in report["tasks"].items() if v["split"] == split]
        if rows and split == "test" and "train" in report:
            lines.append("| *test tasks* | |" + (" |" if paper_column else ""))
        for key, row in rows:
            name = key.removesuffix("/test")
            label = PAPER_TASK_NAMES.get(name, name) + ("" if key == name else " (test)")
            line = f"| {label} | {cell(row, True)} |"
            lines.append(line + (f" {paper.get(key, '—')} |" if paper_column else ""))
    for split, label in AVERAGE_ROWS.items():
        if split in report:
            line = f"| **{label}** | {cell(report[split], False)} |"
            lines.append(line + (f" {paper[split]} |" if paper_column else ""))
    return lines


def held_out_lines(held_out: dict | None) -> list[str]:
    """What report.md's header says of the tasks the belief was trained on."""
    if held_out is None:
        return []
    if held_out["pretraining_tasks"] == UNKNOWN:
        return ["Belief: pretraining tasks unknown (its checkpoint has no record of them), so "
                "whether the test tasks were held out cannot be told.", ""]
    seen = held_out["seen_test_tasks"]
    if seen:
        return [f"**Not held out:** the belief was trained on the test task(s) "
                f"{', '.join(seen)} (scored with --allow-seen-tasks); their figures are no "
                "evidence of generalisation.", ""]
    return ["Belief: no test task scored here was in its training data.", ""]


def format_report(report: dict) -> str:
    """report.md: the paper's return and success tables, then the final-episode gains."""
    config = report["config"]
    lines = [
        f"# Evaluation on {config['benchmark']} ({config['split']})", "",
        f"Agent: {_subject(config)}. One meta-episode of n_H = {config['episodes_per_meta']} "
        f"episodes of H = {config['max_steps']} steps per variation, the first "
        f"{config['variations']} variations of each task (benchmark seed "
        f"{config['benchmark_seed']}, seed {config['seed']})"
        + ("; mean action, the belief carried over the meta-episode" if config["agent"] == "policy"
           else "") + ". Cells: mean ± std over the variations.", ""]
    lines += held_out_lines(report.get("held_out"))
    if config["benchmark"] == "ML10":
        lines += ["The CRAFT column is the paper's figures (its tables *Return comparison* and "
                  "*Success rate comparison* on ML-10), for reference; they were not produced "
                  "here.", ""]
    lines += ["## Return", "", *_table(report, "return", PAPER_CRAFT_RETURN, 1), "",
              "## Success rate", "", *_table(report, "success", PAPER_CRAFT_SUCCESS, 3), "",
              "## Last episode against the meta-episode's mean", "",
              "| Task | R_f | R_f − mean R | S_f | S_f − mean S |", "|---|---|---|---|---|"]
    for key, row in report["tasks"].items():
        lines.append(f"| {key} | {row['final_return']:.1f} | "
                     f"{row['final_minus_mean_return']:+.1f} ± "
                     f"{row['final_minus_mean_return_std']:.1f} | {row['final_success']:.3f} | "
                     f"{row['final_minus_mean_success']:+.3f} ± "
                     f"{row['final_minus_mean_success_std']:.3f} |")
    for split, label in AVERAGE_ROWS.items():
        if split in report:
            row = report[split]
            lines.append(f"| **{label}** | {row['final_return']:.1f} | "
                         f"{row['final_minus_mean_return']:+.1f} | {row['final_success']:.3f} | "
                         f"{row['final_minus_mean_success']:+.3f} |")
    if "official" in report:
        official = report["official"]
        s = official["settings"]
        lines += ["", "## metaworld.evaluation.metalearning_evaluation (test split)", "",
                  f"{s['num_evals']} evaluations x {s['meta_batch_size']} envs: "
                  f"{s['adaptation_episodes']} adaptation episodes, then "
                  f"{s['evaluation_episodes']} scored episodes that end at success; episodes "
                  f"of at most {s['max_episode_steps']} steps.", "",
                  f"Success rate **{official['success']:.3f}**, mean return "
                  f"**{official['return']:.1f}**.", "", "| Task | success |", "|---|---|",
                  *[f"| {k} | {v:.3f} |" for k, v in official["task_success"].items()]]
    timing = report["timing"]
    lines += ["", f"{timing['frames']:,} frames in {timing['wall_s']:.1f} s "
              f"({timing['frames_per_s']:,.0f} frames/s).", ""]
    return "\n".join(lines)

