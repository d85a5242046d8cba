"""``craft finetune``: online PPO meta-training on Bayes-adaptive meta-episodes, with a belief.

Read top to bottom: the config (every hyperparameter in one place); the belief and agent; one
meta-episode rollout; the belief's own ELBO updates and the PPO update (the algorithm); then,
below the banner, the plumbing: experience dataset, checkpoints, resume, logging.

One update = one meta-episode in each of ``num_envs`` environments: n_H episodes of
``max_steps`` on one training-task variation (the paper's Algorithm 1). The belief reads the
whole meta-episode through the incremental ``step`` API, carried across the episode resets and
cleared between meta-episodes. Episode ends inside a meta-episode are not terminal; the
meta-episode's end is a truncation, bootstrapped with the value of the state it reached.

Gradient isolation (the paper's central design choice): the belief's outputs come from
``step`` under ``torch.no_grad`` and enter the agent detached; the belief learns only from its
own ELBO (``finetune`` and ``scratch`` modes), on meta-episodes sampled from a FIFO buffer.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from craft_data.benchmarks import (
    VARIATIONS_PER_TASK,
    TaskVariations,
    load_benchmark,
    validate_benchmark,
)
from craft_data.collection_store import CollectionStore, collection_status
from craft_data.contexts import ContextData, load_contexts, sample_windows
from craft_data.lerobot_io import collection_features, silence_lerobot_logging
from craft_data.rollout import ACTION_DIM, STATE_DIM
from craft_data.vector_env import MetaVectorEnv, StepResult, pipelined_steps, split_groups
from craft_model import MODEL_TYPES, BeliefModel, build_belief, load_belief, save_belief
from craft_model.configuration_policy import PolicyConfig
from craft_model.modeling_policy import ActorCritic
from pipelines.cluster import check_backend, make_vector_env
from pipelines.config_file import merge_options
from pipelines.output_lock import locks_output
from pipelines.ppo import PPOConfig, ReturnScaler, generalized_advantages, ppo_update
from pipelines.pretrain import needs_actions, resolve_device, to_tensors
from pipelines.progress import FrameProgress
from pipelines.run_dir import (
    MetricsLog,
    check_same_settings,
    last_checkpoint,
    new_checkpoint_dir,
    publish_checkpoint,
    refuse_existing,
    write_json,
)
from pipelines.seen_tasks import check_held_out, with_online_training
from pipelines.tracking import open_tracker, require_wandb

BELIEFS = (*MODEL_TYPES, "none")
BELIEF_MODES = ("frozen", "finetune", "scratch")
# dtypes of the keys and values a belief step caches in rollouts (craft_model's
# BeliefModel.start): bfloat16 about halves the cost of a CRAFT step on long contexts
# (bench/belief_step.py), its beliefs within about 2e-2 of float32's on a trained model
# (bench/belief_kv_quant.py)
KV_DTYPES = ("bfloat16", "float32")


def kv_dtype(name: str) -> torch.dtype:
    """The torch dtype of ``--belief-kv-dtype`` ``name``; a ValueError for any other name."""
    if name not in KV_DTYPES:
        raise ValueError(f"unknown --belief-kv-dtype {name!r}; valid: {', '.join(KV_DTYPES)}")
    return getattr(torch, name)


@dataclass
class ELBOConfig:
    """The belief's online updates (the paper's table, "Belief Model" rows)."""

    lr: float = 1e-3  # Adam
    buffer_size: int = 1000  # meta-episodes kept (FIFO)
    batch_size: int = 10  # n_ELBO: meta-episodes per ELBO update
    updates: int = 10  # ELBO updates per PPO update
    context_len: int | None = None  # window per meta-episode; None: the whole meta-episode

    def __post_init__(self) -> None:
        for name in ("lr", "buffer_size", "batch_size", "updates"):
            if not getattr(self, name) > 0:
                raise ValueError(f"elbo {name} must be positive, got {getattr(self, name)}")
        if self.context_len is not None and self.context_len < 2:
            raise ValueError(f"elbo context_len must be at least 2, got {self.context_len}")


@dataclass
class FinetuneConfig:
    out: Path  # the run directory
    belief: str = "craft"  # craft, craft-sd, gru, varibad, or none (plain PPO)
    belief_init: str | None = None  # run dir, checkpoint dir or hub model id
    belief_mode: str = "scratch"  # frozen, finetune (pretrained + online ELBO), scratch
    benchmark: str = "ML10"  # ML10, ML45, MT50 or one task (ML1); training split only
    variations: int = 50  # the first N variations of each training task
    benchmark_seed: int = 0  # decides the variations (as ``craft collect --seed`` does)
    frames: int = 2_000_000  # environment steps in all
    num_envs: int = 10
    episodes_per_meta: int = 10  # n_H
    max_steps: int = 500  # H, MetaWorld's horizon
    workers: int = 0  # environment processes; 0: one per core
    step_groups: int = 1  # groups of environments whose steps overlap (1: lockstep)
    backend: str = "local"  # environment workers: local processes, or ray actors
    ray_address: str | None = None  # ray: auto, HOST:PORT, or None (a local instance)
    seed: int = 0  # environments, policy sampling, minibatches, ELBO draws
    device: str = "auto"
    belief_kv_dtype: str = "bfloat16"  # the rollouts' belief step cache: bfloat16 or float32
    eval_every: int = 0  # updates between evaluations on train and test tasks; 0: none
    eval_variations: int = 2  # evaluated variations of each train and test task
    checkpoint_every: int = 5  # updates between checkpoints (and at the end)
    experience: bool = True  # write RUN/experience/, a LeRobot dataset of every meta-episode
    normalize_rewards: bool = True  # divide rewards by the running std of the return
    ppo: PPOConfig = field(default_factory=PPOConfig)
    elbo: ELBOConfig = field(default_factory=ELBOConfig)
    model: dict = field(default_factory=dict)  # belief config overrides (scratch only)
    wandb: bool = False  # also log the TensorBoard curves to Weights & Biases
    allow_seen_tasks: bool = False  # --eval-every may score test tasks the belief trained on
    resume: bool = False
    show_progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if isinstance(self.ppo, Mapping):
            self.ppo = PPOConfig(**self.ppo)
        if isinstance(self.elbo, Mapping):
            self.elbo = ELBOConfig(**self.elbo)
        if self.belief not in BELIEFS:
            raise ValueError(f"unknown --belief {self.belief!r}; valid: {', '.join(BELIEFS)}")
        if self.belief_mode not in BELIEF_MODES:
            raise ValueError(f"unknown --belief-mode {self.belief_mode!r}; valid: "
                             f"{', '.join(BELIEF_MODES)}")
        if self.belief == "none":
            if self.belief_init:
                raise ValueError("--belief none takes no --belief-init")
        elif self.belief_mode in ("frozen", "finetune") and not self.belief_init:
            raise ValueError(f"--belief-mode {self.belief_mode} needs pretrained weights: pass "
                             "--belief-init RUN (or use --belief-mode scratch)")
        elif self.belief_mode == "scratch" and self.belief_init:
            raise ValueError("--belief-mode scratch starts from random weights; drop "
                             "--belief-init, or use --belief-mode finetune or frozen")
        if self.model and (self.belief == "none" or self.belief_init):
            raise ValueError("--model overrides apply to a belief built from scratch only")
        validate_benchmark(self.benchmark, "train")
        check_backend(self.backend, self.ray_address)
        for name in ("num_envs", "episodes_per_meta", "max_steps", "checkpoint_every",
                     "variations", "step_groups"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, "
                                 f"got {getattr(self, name)}")
        if not 1 <= self.eval_variations <= VARIATIONS_PER_TASK:
            raise ValueError(f"--eval-variations must be in 1..{VARIATIONS_PER_TASK}, "
                             f"got {self.eval_variations}")
        for name in ("workers", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, "
                                 f"got {getattr(self, name)}")
        if self.frames < self.frames_per_update:
            raise ValueError(f"--frames {self.frames:,} is less than one update: "
                             f"{self.num_envs} envs x {self.episodes_per_meta} episodes x "
                             f"{self.max_steps} steps = {self.frames_per_update:,} frames")
        if self.learns_belief and not self.experience:
            raise ValueError("a belief that learns online rebuilds its replay buffer from "
                             "RUN/experience on --resume: --no-experience needs "
                             "--belief-mode frozen or --belief none")
        resolve_device(self.device)
        kv_dtype(self.belief_kv_dtype)
        if self.wandb:
            require_wandb()

    @property
    def frames_per_update(self) -> int:
        return self.num_envs * self.episodes_per_meta * self.max_steps

    @property
    def updates(self) -> int:
        return self.frames // self.frames_per_update

    @property
    def learns_belief(self) -> bool:
        return self.belief != "none" and self.belief_mode in ("finetune", "scratch")

    @property
    def env_workers(self) -> int:
        return min(self.workers or os.cpu_count() or 1, self.num_envs)

    def to_json(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        d.pop("show_progress")
        return d


# Settings a resumed run must share with the run it continues (frames may grow).
RESUME_IDENTITY = ("belief", "belief_init", "belief_mode", "benchmark", "variations",
                   "benchmark_seed", "num_envs", "episodes_per_meta", "max_steps", "seed",
                   "normalize_rewards", "ppo", "elbo", "model", "experience")


def config_from(options: Mapping, file: str | os.PathLike | None = None) -> FinetuneConfig:
    """Defaults < the ``--config`` file's ``[finetune]`` table < ``options`` (the flags given;
    None = not given). Nested tables (``ppo``, ``elbo``, ``model``) merge key by key."""
    return merge_options("finetune", FinetuneConfig, options, file,
                         nested=("ppo", "elbo", "model"), required=("out",))


# -- the belief and the agent --------------------------------------------------------------------

def prepare_belief(config: FinetuneConfig, device: torch.device) -> BeliefModel | None:
    """The run's belief (pretrained or fresh), checked against the benchmark before any env."""
    if config.belief == "none":
        return None
    if config.belief_init:
        belief = load_belief(config.belief_init, expected_type=config.belief,
                             device=device)
    else:
        belief = build_belief(config.belief, state_dim=STATE_DIM, action_dim=ACTION_DIM,
                              **config.model).to(device)
    cfg = belief.config
    if cfg.state_dim != STATE_DIM:
        raise ValueError(f"--belief-init {config.belief_init} reads {cfg.state_dim}-d states; "
                         f"{config.benchmark} observations are {STATE_DIM}-d")
    if (belief.uses_actions or belief.state_decoder is not None) and cfg.action_dim != ACTION_DIM:
        raise ValueError(f"--belief-init {config.belief_init} takes {cfg.action_dim}-d actions; "
                         f"{config.benchmark} actions are {ACTION_DIM}-d")
    context = config.episodes_per_meta * config.max_steps + 1  # + the bootstrap state
    if context > cfg.max_context_len:
        raise ValueError(f"a meta-episode is {context} tokens, more than the belief's "
                         f"max_context_len {cfg.max_context_len}")
    return belief.eval()


def build_agent(belief: BeliefModel | None) -> ActorCritic:
    latent = 0 if belief is None else belief.config.latent_dim
    return ActorCritic(PolicyConfig(state_dim=STATE_DIM, action_dim=ACTION_DIM,
                                    belief_dim=latent))


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Rollouts run tiny batches: one thread, so the environment processes keep the cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# -- one meta-episode ----------------------------------------------------------------------------

@dataclass
class Rollout:
    """One meta-episode of N environments, T = n_H x H steps; arrays (T, N, ...)."""

    states: np.ndarray  # (T, N, S) s_t, the goal zeroed
    goals: np.ndarray  # (T, N, 3) privileged, for the experience dataset only
    beliefs: np.ndarray | None  # (T, N, 2L) (mu, sigma) the policy acted on
    actions: np.ndarray  # (T, N, A) sampled (unclipped: the log-probs are of these)
    logprobs: np.ndarray  # (T, N)
    values: np.ndarray  # (T, N)
    rewards: np.ndarray  # (T, N) r_{t+1}
    success: np.ndarray  # (T, N) bool
    episode_end: np.ndarray  # (T, N) bool
    bootstrap_value: np.ndarray  # (N,) V of the state the meta-episode stopped in
    tasks: list[str]  # (N,)
    variations: np.ndarray  # (N,)

    @property
    def frames(self) -> int:
        return self.rewards.size


class BeliefTracker:
    """A belief's incremental context over a batch of meta-episodes, with the alignment of
    ``craft_model.modeling_belief``: each state is stepped with the reward of arriving in it,
    whether it starts an episode, and (models that use them) the action executed before it.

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
                actions: torch.Tensor) -> None:
        """What the step from the last stepped states gave; ``actions``: as executed."""
        self.arrival = torch.from_numpy(np.asarray(rewards, np.float32)).to(self.device)
        self.reset = torch.from_numpy(np.asarray(episode_ends, bool)).to(self.device)
        self.prev_action = actions


def run_meta_episode(venv: MetaVectorEnv, agent: ActorCritic, belief: BeliefModel | None,
                     device: torch.device, deterministic: bool = False,
                     kv_dtype: torch.dtype | None = None, step_groups: int = 1) -> Rollout:
    """Act for one meta-episode in every environment (Algorithm 1: step, observe, act).

    The environments step in ``step_groups`` groups whose steps overlap
    (``craft_data.vector_env.pipelined_steps``), each with its own belief context; a context
    lives for this meta-episode only: a new ``BeliefTracker`` is a cleared one.
    """
    N, T = venv.num_envs, venv.episodes_per_meta * venv.max_steps
    obs = venv.reset()
    tasks, variations = list(venv.tasks), venv.variations.copy()
    states = np.empty((T, N, STATE_DIM), np.float32)
    goals = np.empty((T, N, 3), np.float32)
    actions = np.empty((T, N, ACTION_DIM), np.float32)
    logprobs, values, rewards = (np.empty((T, N), np.float32) for _ in range(3))
    success, episode_end = np.empty((T, N), bool), np.empty((T, N), bool)
    final_obs = np.empty((N, STATE_DIM), np.float32)
    groups = split_groups(N, step_groups)
    beliefs, trackers = None, []
    if belief is not None:
        beliefs = np.empty((T, N, 2 * belief.config.latent_dim), np.float32)
        trackers = [BeliefTracker(belief, len(envs), device, kv_dtype) for envs in groups]
    executed: list[torch.Tensor | None] = [None] * len(groups)
    policy = agent.rollout_policy()  # the agent as it is until the update after this rollout

    def act(g: int, t: int, group_obs: np.ndarray) -> np.ndarray:
        envs = groups[g]
        s = torch.from_numpy(group_obs).to(device)
        b = None
        if trackers:
            b = trackers[g].step(s)
            beliefs[t, envs] = b.cpu().numpy()
        action, logprob, value = policy.act(s, b, deterministic=deterministic)
        action_np = action.cpu().numpy()
        states[t, envs], goals[t, envs], actions[t, envs] = group_obs, venv.goals[envs], action_np
        logprobs[t, envs], values[t, envs] = logprob.cpu().numpy(), value.cpu().numpy()
        executed[g] = action.clamp(-1.0, 1.0)  # what the environment executes
        return action_np

    def observe(g: int, t: int, step: StepResult) -> None:
        envs = groups[g]
        rewards[t, envs], success[t, envs] = step.reward, step.success
        episode_end[t, envs], final_obs[envs] = step.episode_end, step.final_obs
        if trackers:
            trackers[g].observe(step.reward, step.episode_end, executed[g])

    pipelined_steps(venv, T, groups, obs, act, observe)
    # the meta-episode's end is a truncation: bootstrap with V(s_T, belief at s_T)
    bootstrap = np.empty(N, np.float32)
    for g, envs in enumerate(groups):
        s = torch.from_numpy(final_obs[envs]).to(device)
        b = None
        if trackers:
            trackers[g].reset = torch.zeros_like(trackers[g].reset)  # s_T is no new episode
            b = trackers[g].step(s)
        with torch.no_grad():
            bootstrap[envs] = agent.value(s, b).cpu().numpy()
    return Rollout(states, goals, beliefs, actions, logprobs, values, rewards, success,
                   episode_end, bootstrap, tasks, variations)


def episode_stats(rollout: Rollout, episodes_per_meta: int) -> dict:
    """Return and success per episode, their means, the last episode's, and per task."""
    T, N = rollout.rewards.shape
    H = T // episodes_per_meta
    returns = rollout.rewards.reshape(episodes_per_meta, H, N).sum(1)  # (n_H, N)
    succeeded = rollout.success.reshape(episodes_per_meta, H, N).any(1)  # (n_H, N)
    stats = {"return": float(returns.mean()), "success": float(succeeded.mean()),
             "final_return": float(returns[-1].mean()),
             "final_success": float(succeeded[-1].mean())}
    per_task: dict[str, list[float]] = {}
    for k, task in enumerate(rollout.tasks):
        per_task.setdefault(task, []).append(float(succeeded[:, k].mean()))
    stats["task_success"] = {t: float(np.mean(v)) for t, v in sorted(per_task.items())}
    return stats


# -- the belief's own updates --------------------------------------------------------------------

class MetaEpisodeBuffer:
    """The last ``capacity`` meta-episodes (FIFO), as a :class:`ContextData` to sample from.

    Slots are allocated once (their pages only as they fill); a context is one slot.
    """

    def __init__(self, capacity: int, frames: int, with_actions: bool,
                 episode_len: int) -> None:
        self.capacity, self.frames, self.filled, self.next = capacity, frames, 0, 0
        resets = np.zeros(capacity * frames, bool)
        resets[::episode_len] = True
        last = np.roll(resets, -1)
        self.data = ContextData(
            states=np.zeros((capacity * frames, STATE_DIM), np.float32),
            next_rewards=np.zeros(capacity * frames, np.float32), resets=resets,
            episode_last=last, context_starts=np.arange(capacity, dtype=np.int64) * frames,
            context_lengths=np.full(capacity, frames, np.int64),
            context_tasks=[""] * capacity, context_groups=np.arange(capacity),
            actions=np.zeros((capacity * frames, ACTION_DIM), np.float32) if with_actions
            else None)

    def add(self, states: np.ndarray, next_rewards: np.ndarray, actions: np.ndarray | None,
            task: str) -> None:
        """One meta-episode: states (T, S), next_rewards (T,), actions (T, A) as executed."""
        frames = slice(self.next * self.frames, (self.next + 1) * self.frames)
        self.data.states[frames] = states
        self.data.next_rewards[frames] = next_rewards
        if self.data.actions is not None:
            self.data.actions[frames] = actions
        self.data.context_tasks[self.next] = task
        self.next = (self.next + 1) % self.capacity
        self.filled = min(self.filled + 1, self.capacity)

    def add_rollout(self, rollout: Rollout) -> None:
        executed = np.clip(rollout.actions, -1.0, 1.0)
        for k in range(rollout.rewards.shape[1]):
            self.add(rollout.states[:, k], rollout.rewards[:, k], executed[:, k],
                     rollout.tasks[k])

    def sample(self, batch_size: int, context_len: int, rng: np.random.Generator):
        return sample_windows(self.data, np.arange(self.filled), batch_size, context_len, rng)


def set_normalization_from(belief: BeliefModel, rollout: Rollout) -> None:
    """A belief trained from scratch normalises with its first meta-episodes' statistics."""
    states = rollout.states.reshape(-1, STATE_DIM).astype(np.float64)
    rewards = rollout.rewards.reshape(-1).astype(np.float64)
    belief.set_normalization(states.mean(0), states.std(0), rewards.mean(),
                             max(rewards.std(), 1e-6))


def elbo_updates(belief: BeliefModel, optimizer: torch.optim.Optimizer,
                 buffer: MetaEpisodeBuffer, config: ELBOConfig, rng: np.random.Generator,
                 device: torch.device) -> dict[str, float]:
    """``config.updates`` ELBO steps on meta-episodes drawn from the buffer."""
    belief.train()
    totals: dict[str, float] = {}
    context_len = config.context_len or buffer.frames
    for _ in range(config.updates):
        batch = to_tensors(buffer.sample(config.batch_size, context_len, rng), device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            losses = belief.elbo(batch)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        optimizer.step()
        for k, v in losses.items():
            totals[k] = totals.get(k, 0.0) + float(v.detach()) / config.updates
    belief.eval()
    return totals


# -- the PPO update ------------------------------------------------------------------------------

def ppo_step(agent: ActorCritic, optimizer: torch.optim.Optimizer, rollout: Rollout,
             scaler: ReturnScaler | None, config: PPOConfig, device: torch.device,
             generator: torch.Generator) -> dict[str, float]:
    """GAE over the meta-episode (truncated at its end), then the clipped PPO epochs."""
    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(x).to(device)

    rewards = tensor(rollout.rewards)
    if scaler is not None:
        rewards = scaler(rewards)
    values = tensor(rollout.values)
    next_values = torch.cat([values[1:], tensor(rollout.bootstrap_value)[None]])
    truncated = torch.zeros_like(rewards, dtype=torch.bool)
    truncated[-1] = True  # episode ends inside the meta-episode are neither
    advantages, returns = generalized_advantages(
        rewards, values, next_values, torch.zeros_like(truncated), truncated,
        config.gamma, config.gae_lambda)
    T, N = rewards.shape
    beliefs = None if rollout.beliefs is None else tensor(rollout.beliefs).reshape(T * N, -1)
    return ppo_update(agent, optimizer, config, tensor(rollout.states).reshape(T * N, -1),
                      beliefs, tensor(rollout.actions).reshape(T * N, -1),
                      tensor(rollout.logprobs).reshape(-1), advantages.reshape(-1),
                      returns.reshape(-1), generator)


# ================================================================================================
# Plumbing: experience dataset, checkpoints, resume, logging.
# ================================================================================================

EXPERIENCE = "experience"
TRAINER_STATE = "trainer_state.pt"
POLICY_WEIGHTS = "policy.safetensors"
POLICY_CONFIG = "policy_config.json"


class Experience:
    """``RUN/experience/``: every training meta-episode as LeRobot data (``craft pretrain``
    reads it as is). Committed with each checkpoint; the commit before stays, so a kill between
    the two rolls the data back to what the checkpoint saw."""

    def __init__(self, store: CollectionStore) -> None:
        self.store = store

    @staticmethod
    def settings(config: FinetuneConfig) -> dict:
        return {"source": "craft finetune", "benchmark": config.benchmark,
                "belief": config.belief, "belief_mode": config.belief_mode,
                "seed": config.seed, "episodes_per_meta": config.episodes_per_meta,
                "max_steps": config.max_steps,
                "total_meta_episodes": config.updates * config.num_envs,
                "collect_flags": "(written by craft finetune: resume the run instead)",
                "observation_note": "observation.state has the goal (dims 36-38) zeroed; "
                                    "observation.goal is privileged and never a model input"}

    @classmethod
    def open(cls, run: Path, config: FinetuneConfig, meta_episodes: int) -> Experience:
        """Create, or roll back to ``meta_episodes`` (the checkpoint's count) and reopen."""
        root, repo_id = run / EXPERIENCE, f"local/{run.name}-experience"
        commit_every = 1 << 62  # commits come with checkpoints only
        if not root.exists():
            features = collection_features(STATE_DIM, ACTION_DIM, record_actions=True,
                                           noise_column=False)
            return cls(CollectionStore.create(root, repo_id, features, cls.settings(config),
                                              commit_every, keep_commits=2))
        status = collection_status(root)
        if status is not None and status.complete:
            store = CollectionStore.reopen(root, repo_id, commit_every, cls.settings(config),
                                           keep_commits=2)
        else:
            store = CollectionStore.recover(root, repo_id, commit_every, upto=meta_episodes,
                                            keep_commits=2)
        if store.written != meta_episodes:
            raise ValueError(f"{root} holds {store.written} meta-episodes, the checkpoint "
                             f"expects {meta_episodes}: it cannot be resumed consistently")
        return cls(store)

    def append(self, rollout: Rollout, episodes_per_meta: int) -> None:
        T, N = rollout.rewards.shape
        H = T // episodes_per_meta
        executed = np.clip(rollout.actions, -1.0, 1.0)
        done = np.zeros(H, bool)
        done[-1] = True
        for k in range(N):
            index = self.store.written
            episodes = []
            for e in range(episodes_per_meta):
                f = slice(e * H, (e + 1) * H)
                episodes.append({
                    "observation.state": rollout.states[f, k],
                    "observation.goal": rollout.goals[f, k], "action": executed[f, k],
                    "next.reward": rollout.rewards[f, k], "next.done": done,
                    "next.success": rollout.success[f, k],
                    "variation_index": np.full(H, rollout.variations[k], np.int64),
                    "meta_episode_index": np.full(H, index, np.int64),
                    "episode_in_meta": np.full(H, e, np.int64)})
            self.store.append(index, rollout.tasks[k], episodes, final=False)

    def commit(self, final: bool) -> int:
        if final:
            self.store.complete()
        else:
            self.store.commit()
        return self.store.written


def rebuild_buffer(buffer: MetaEpisodeBuffer, run: Path, meta_episodes: int,
                   with_actions: bool) -> None:
    """On resume: the buffer is the experience dataset's last ``capacity`` meta-episodes."""
    if meta_episodes == 0:
        return
    data = load_contexts([run / EXPERIENCE], with_actions=with_actions)
    first = max(0, data.num_contexts - buffer.capacity)
    for c in range(first, data.num_contexts):
        frames = slice(data.context_starts[c], data.context_starts[c] + data.context_lengths[c])
        buffer.add(data.states[frames], data.next_rewards[frames],
                   None if data.actions is None else data.actions[frames],
                   data.context_tasks[c])


@dataclass
class Learner:
    """Everything a checkpoint holds."""

    agent: ActorCritic
    optimizer: torch.optim.Optimizer
    belief: BeliefModel | None
    belief_optimizer: torch.optim.Optimizer | None
    scaler: ReturnScaler | None
    generator: torch.Generator  # minibatch order
    rng: np.random.Generator  # ELBO draws
    update: int = 0
    frames: int = 0
    experience_meta_episodes: int = 0


def save_checkpoint(run: Path, learner: Learner, venv: MetaVectorEnv) -> Path:
    tmp = new_checkpoint_dir(run, learner.update)
    if learner.belief is not None:  # at the top: load_belief(RUN) finds it
        save_belief(learner.belief, tmp)
    save_file({k: v.detach().cpu().contiguous() for k, v in learner.agent.state_dict().items()},
              str(tmp / POLICY_WEIGHTS))
    (tmp / POLICY_CONFIG).write_text(json.dumps(asdict(learner.agent.config), indent=2) + "\n")
    torch.save({
        "update": learner.update, "frames": learner.frames,
        "experience_meta_episodes": learner.experience_meta_episodes,
        "optimizer": learner.optimizer.state_dict(),
        "belief_optimizer": None if learner.belief_optimizer is None
        else learner.belief_optimizer.state_dict(),
        "scaler": None if learner.scaler is None else learner.scaler.state_dict(),
        "torch_rng": torch.get_rng_state(), "generator": learner.generator.get_state(),
        "numpy_rng": learner.rng.bit_generator.state, "env_rng": venv.rng_states(),
    }, tmp / TRAINER_STATE)
    return publish_checkpoint(run, tmp, learner.update)


def restore_checkpoint(run: Path, learner: Learner, venv: MetaVectorEnv,
                       device: torch.device) -> None:
    checkpoint = last_checkpoint(run)
    tensors = load_file(str(checkpoint / POLICY_WEIGHTS))
    learner.agent.load_state_dict(tensors)
    if learner.belief is not None:
        saved = load_belief(checkpoint, expected_type=learner.belief.model_type, device=device)
        learner.belief.load_state_dict(saved.state_dict())
    # our own file, written by this code: tensors and plain containers only
    state = torch.load(checkpoint / TRAINER_STATE, map_location="cpu", weights_only=True)
    learner.optimizer.load_state_dict(state["optimizer"])
    if learner.belief_optimizer is not None:
        learner.belief_optimizer.load_state_dict(state["belief_optimizer"])
    if learner.scaler is not None:
        learner.scaler.load_state_dict(state["scaler"])
    torch.set_rng_state(state["torch_rng"])
    learner.generator.set_state(state["generator"])
    learner.rng.bit_generator.state = state["numpy_rng"]
    venv.set_rng_states(state["env_rng"])
    learner.update, learner.frames = int(state["update"]), int(state["frames"])
    learner.experience_meta_episodes = int(state["experience_meta_episodes"])


def load_policy(run: Path, device: torch.device) -> tuple[ActorCritic, BeliefModel | None]:
    """The run's last policy (with its running normalisation) and belief, frozen."""
    checkpoint = last_checkpoint(run)
    config = PolicyConfig(**json.loads((checkpoint / POLICY_CONFIG).read_text()))
    agent = ActorCritic(config)
    agent.load_state_dict(load_file(str(checkpoint / POLICY_WEIGHTS)))
    belief = load_belief(checkpoint, device=device) if config.belief_dim else None
    if belief is not None and belief.config.latent_dim != config.belief_dim:
        raise ValueError(f"{run}: the policy takes a {config.belief_dim}-d belief, the belief "
                         f"gives {belief.config.latent_dim}")
    return agent.to(device).eval(), belief


def check_resumable(run: Path, config: FinetuneConfig) -> None:
    if last_checkpoint(run) is None:
        raise ValueError(f"{run} has no checkpoint to resume from")
    check_same_settings(run, config.to_json(), RESUME_IDENTITY)


def training_tasks(config: FinetuneConfig, split: str = "train") -> list[TaskVariations]:
    return list(load_benchmark(config.benchmark, split, config.variations,
                               config.benchmark_seed))


def evaluation_tasks(config: FinetuneConfig) -> list[TaskVariations]:
    """The first ``eval_variations`` variations of every train and test task (MT50: train)."""
    tasks = list(load_benchmark(config.benchmark, "train",
                                min(config.eval_variations, config.variations),
                                config.benchmark_seed))
    if config.benchmark != "MT50":
        tasks += load_benchmark(config.benchmark, "test", config.eval_variations,
                                config.benchmark_seed)
    return tasks


def record_training(config: FinetuneConfig, belief: BeliefModel | None,
                    tasks: list[TaskVariations]) -> dict | None:
    """Add this run's online ELBO tasks to the belief's record, then refuse evaluations of
    test tasks it was trained on (``pipelines.seen_tasks``); what config.json says of it."""
    if belief is None:
        return None
    if config.belief_mode == "scratch":
        belief.trained_on = {"tasks": {}, "datasets": []}
    if config.learns_belief:
        belief.trained_on = with_online_training(belief.trained_on, tasks)
    if not config.eval_every:
        return None
    return check_held_out(belief.trained_on, evaluation_tasks(config), config.allow_seen_tasks,
                          "craft finetune --eval-every")


def evaluate_agent(config: FinetuneConfig, eval_envs: dict[str, MetaVectorEnv],
                   agent: ActorCritic, belief: BeliefModel | None, device: torch.device) -> dict:
    """``craft evaluate``'s evaluation on :func:`evaluation_tasks`: one meta-episode per
    variation, mean action, nothing learned; the same variations and resets every time, so that
    the curves compare checkpoints, not draws. Keys ``eval_{train,test}_{metric}``."""
    from pipelines.evaluate import evaluate_policy  # pipelines.evaluate builds on this module

    tasks = evaluation_tasks(config)
    if "all" not in eval_envs:
        meta_episodes = sum(len(t.variations) for t in tasks)
        eval_envs["all"] = make_vector_env(tasks, min(config.num_envs, meta_episodes),
                                           config.env_workers, config.episodes_per_meta,
                                           config.max_steps, config.seed + 10_000,
                                           config.backend, config.ray_address)
    summary = evaluate_policy(eval_envs["all"], tasks, agent, belief, device,
                              config.eval_variations, config.seed + 10_000,
                              kv_dtype(config.belief_kv_dtype), config.step_groups)
    return {f"eval_{split}_{k}": v for split, stats in summary.items()
            for k, v in stats.items() if k != "tasks"}


@locks_output
def finetune(config: FinetuneConfig) -> Path:
    """Train (or continue) the agent, and the belief where it learns; return the run dir."""
    run = config.out
    device = resolve_device(config.device)
    refuse_existing(run, config.resume)
    resumed = config.resume and run.exists() and last_checkpoint(run) is not None
    if resumed:
        check_resumable(run, config)
    torch.manual_seed(config.seed)  # a scratch belief's and the agent's initial weights
    # every refusal above and here happens before an environment starts
    belief = prepare_belief(config, device)
    silence_lerobot_logging()
    tasks = training_tasks(config)
    held_out = record_training(config, belief, tasks)
    agent = build_agent(belief).to(device)
    learner = Learner(
        agent=agent, optimizer=torch.optim.Adam(agent.parameters(), lr=config.ppo.lr, eps=1e-5),
        belief=belief,
        belief_optimizer=torch.optim.Adam(belief.parameters(), lr=config.elbo.lr)
        if config.learns_belief else None,
        scaler=ReturnScaler(config.ppo.gamma).to(device) if config.normalize_rewards else None,
        generator=torch.Generator().manual_seed(config.seed),
        rng=np.random.default_rng([config.seed, 2]))
    with_actions = belief is not None and needs_actions(config.belief)
    buffer = MetaEpisodeBuffer(config.elbo.buffer_size,
                               config.episodes_per_meta * config.max_steps, with_actions,
                               config.max_steps) if config.learns_belief else None

    venv = make_vector_env(tasks, config.num_envs, config.env_workers, config.episodes_per_meta,
                           config.max_steps, config.seed, config.backend, config.ray_address)
    eval_envs: dict[str, MetaVectorEnv] = {}
    try:
        if resumed:
            restore_checkpoint(run, learner, venv, device)
        else:
            run.mkdir(parents=True, exist_ok=True)
            write_json(run / "config.json", {
                **config.to_json(), "device": str(device), "updates": config.updates,
                "frames_per_update": config.frames_per_update,
                "env_workers": config.env_workers,
                "policy_config": asdict(agent.config),
                "belief_config": None if belief is None else asdict(belief.config),
                "tasks": [t.name for t in tasks], "held_out": held_out})
        if learner.update >= config.updates:  # resumed a finished run: nothing to do
            return run
        experience = (Experience.open(run, config, learner.experience_meta_episodes)
                      if config.experience else None)
        if buffer is not None:
            rebuild_buffer(buffer, run, learner.experience_meta_episodes, with_actions)
        _train(config, run, learner, venv, eval_envs, buffer, experience, device)
    finally:
        venv.close()
        for env in eval_envs.values():
            env.close()
    return run


def _train(config: FinetuneConfig, run: Path, learner: Learner, venv: MetaVectorEnv,
           eval_envs: dict[str, MetaVectorEnv], buffer: MetaEpisodeBuffer | None,
           experience: Experience | None, device: torch.device) -> None:
    start = learner.update
    log = MetricsLog(run / "metrics.jsonl", resume_step=start if config.resume else None)
    tb = open_tracker(run, config.wandb, purge_step=start if config.resume else None)
    belief, agent = learner.belief, learner.agent
    with FrameProgress(config.updates * config.frames_per_update, learner.frames,
                       config.episodes_per_meta * config.num_envs, config.show_progress,
                       "finetune") as bar:
        for update in range(start + 1, config.updates + 1):
            tick = time.perf_counter()
            with torch_threads(1):
                rollout = run_meta_episode(venv, agent, belief, device,
                                           kv_dtype=kv_dtype(config.belief_kv_dtype),
                                           step_groups=config.step_groups)
            rollout_s = time.perf_counter() - tick
            record: dict = {"step": update, "frames": learner.frames + rollout.frames}
            stats = episode_stats(rollout, config.episodes_per_meta)

            tick = time.perf_counter()
            if buffer is not None:  # the belief's own ELBO (Algorithm 1: before PPO)
                if update == 1 and config.belief_mode == "scratch":
                    set_normalization_from(belief, rollout)
                buffer.add_rollout(rollout)
                elbo = elbo_updates(belief, learner.belief_optimizer, buffer, config.elbo,
                                    learner.rng, device)
                record.update({f"elbo_{k}": v for k, v in elbo.items()})
            elbo_s = time.perf_counter() - tick

            tick = time.perf_counter()
            losses = ppo_step(agent, learner.optimizer, rollout, learner.scaler, config.ppo,
                              device, learner.generator)
            # after the update, so that the update saw the inputs the rollout acted on
            agent.state_norm.update(torch.from_numpy(rollout.states).to(device))
            ppo_s = time.perf_counter() - tick

            tick = time.perf_counter()
            if experience is not None:
                experience.append(rollout, config.episodes_per_meta)
            learner.update, learner.frames = update, record["frames"]
            final = update == config.updates
            if update % config.checkpoint_every == 0 or final:
                if experience is not None:
                    learner.experience_meta_episodes = experience.commit(final)
                save_checkpoint(run, learner, venv)
            io_s = time.perf_counter() - tick

            if config.eval_every and (update % config.eval_every == 0 or final):
                record.update(evaluate_agent(config, eval_envs, agent, belief, device))

            seconds = rollout_s + elbo_s + ppo_s + io_s
            record.update(stats)
            record.update(losses)
            record.update({"sps": rollout.frames / seconds, "rollout_sps":
                           rollout.frames / rollout_s, "rollout_s": rollout_s, "elbo_s": elbo_s,
                           "ppo_s": ppo_s, "io_s": io_s})
            log.write(record)
            for k, v in record.items():  # against frames, as the paper's curves
                if isinstance(v, dict):
                    for task, x in v.items():
                        tb.add_scalar(f"{k}/{task}", x, record["frames"])
                elif k != "step":
                    tb.add_scalar(k, v, record["frames"])
            bar.advance(rollout.frames, sps=record["sps"], success=stats["success"],
                        ret=stats["return"])
    tb.close()
