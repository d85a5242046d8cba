"""``craft finetune``: online PPO meta-training on Bayes-adaptive meta-episodes, with a belief.

Read top to bottom: the config (every hyperparameter in one place; PPO's and the belief's own
updates' in ``pipelines.rl.ppo`` and ``pipelines.rl.belief_updates``); the belief and agent;
then, below the banner, the run: its tasks, checkpoints and resume, and the training loop of
Algorithm 1 (roll out, the belief's ELBO updates, the PPO update, record). The rollout is
``pipelines.rl.rollout.play``; checkpoints and the experience dataset have their own modules.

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

import json
import os
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from craft_data.benchmarks import (
    ACTION_DIM,
    GOAL_DIM,
    STATE_DIM,
    VARIATIONS_PER_TASK,
    TaskVariations,
    load_benchmark,
    validate_benchmark,
)
from craft_data.lerobot_io import silence_lerobot_logging
from craft_data.vector_env import MetaVectorEnv
from craft_model import MODEL_TYPES, BeliefModel, build_belief, load_belief
from craft_model.configuration_policy import PolicyConfig
from craft_model.modeling_policy import ActorCritic
from pipelines.cluster import check_backend, env_workers, make_vector_env
from pipelines.config_file import check_at_least, merge_options
from pipelines.output_lock import locks_output
from pipelines.progress import FrameProgress
from pipelines.rl import ORACLE
from pipelines.rl.belief_updates import (
    ELBOConfig,
    MetaEpisodeBuffer,
    elbo_updates,
    set_normalization_from,
)
from pipelines.rl.checkpoints import Learner, restore_checkpoint, save_checkpoint
from pipelines.rl.experience import Experience, rebuild_buffer
from pipelines.rl.ppo import PPO_PRESETS, PPOConfig, ReturnScaler, ppo_step
from pipelines.rl.rollout import (
    PolicyActor,
    Rollout,
    kv_dtype,
    kv_dtype_name,
    play,
    torch_threads,
)
from pipelines.rl.scoring import evaluate_policy
from pipelines.run_dir import (
    MetricsLog,
    check_same_settings,
    last_checkpoint,
    refuse_existing,
    write_json,
)
from pipelines.seen_tasks import check_held_out, with_online_training
from pipelines.tracking import open_tracker, require_wandb
from pipelines.training import resolve_device

BELIEFS = (*MODEL_TYPES, "none", ORACLE)
BELIEF_MODES = ("frozen", "finetune", "scratch")


@dataclass
class FinetuneConfig:
    out: Path  # the run directory
    belief: str = "craft"  # craft, craft-sd, gru, varibad, none (plain PPO) or oracle
    belief_init: str | None = None  # run dir, checkpoint dir or hub model id
    belief_mode: str = "scratch"  # frozen, finetune (pretrained + online ELBO), scratch
    oracle_noise: float = 0.0  # oracle only: std (metres) of its goal's error per meta-episode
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
    # the rollouts' belief step cache: bfloat16, float32, or auto (the faster here, timed at
    # the run's start and kept on --resume)
    belief_kv_dtype: str = "auto"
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
        if not self.has_belief_model:
            if self.belief_init:
                raise ValueError(f"--belief {self.belief} takes no --belief-init")
        elif self.belief_mode in ("frozen", "finetune") and not self.belief_init:
            raise ValueError(f"--belief-mode {self.belief_mode} needs pretrained weights: pass "
                             "--belief-init RUN (or use --belief-mode scratch)")
        elif self.belief_mode == "scratch" and self.belief_init:
            raise ValueError("--belief-mode scratch starts from random weights; drop "
                             "--belief-init, or use --belief-mode finetune or frozen")
        if not self.oracle_noise >= 0:
            raise ValueError(f"--oracle-noise must be >= 0, got {self.oracle_noise}")
        if self.oracle_noise and self.belief != ORACLE:
            raise ValueError(f"--oracle-noise is the error of an oracle's goal: it needs "
                             f"--belief {ORACLE}, got --belief {self.belief}")
        if self.model and (not self.has_belief_model or self.belief_init):
            raise ValueError("--model overrides apply to a belief built from scratch only")
        if self.ppo.belief_smoothing and not self.has_belief_model:
            raise ValueError(f"--ppo belief_smoothing averages a belief's (mu, sigma) over the "
                             f"steps: --belief {self.belief} has none")
        validate_benchmark(self.benchmark, "train")
        check_backend(self.backend, self.ray_address)
        check_at_least(self, ("num_envs", "episodes_per_meta", "max_steps", "checkpoint_every",
                              "variations", "step_groups"))
        if not 1 <= self.eval_variations <= VARIATIONS_PER_TASK:
            raise ValueError(f"--eval-variations must be in 1..{VARIATIONS_PER_TASK}, "
                             f"got {self.eval_variations}")
        check_at_least(self, ("workers", "eval_every"), 0)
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
        return self.has_belief_model and self.belief_mode in ("finetune", "scratch")

    @property
    def has_belief_model(self) -> bool:
        return self.belief not in ("none", ORACLE)

    @property
    def env_workers(self) -> int:
        return env_workers(self.workers, self.num_envs)

    def to_json(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        d.pop("show_progress")
        return d


# Settings a resumed run must share with the run it continues (frames may grow).
RESUME_IDENTITY = ("belief", "belief_init", "belief_mode", "benchmark", "variations",
                   "benchmark_seed", "num_envs", "episodes_per_meta", "max_steps", "seed",
                   "normalize_rewards", "ppo", "elbo", "model", "experience", "oracle_noise")
# what runs from before the PPO presets, the noisy oracle and the smoothed belief trained with
RESUME_BEFORE = {"ppo": {"preset": "craft", **PPO_PRESETS["craft"], "belief_smoothing": 0.0},
                 "oracle_noise": 0.0}


def config_from(options: Mapping, file: str | os.PathLike | None = None) -> FinetuneConfig:
    """Defaults < the ``--config`` file's ``[finetune]`` table < ``options`` (the flags given;
    None = not given). Nested tables (``ppo``, ``elbo``, ``model``) merge key by key."""
    return merge_options("finetune", FinetuneConfig, options, file,
                         nested=("ppo", "elbo", "model"), required=("out",))


# -- the belief and the agent --------------------------------------------------------------------

def prepare_belief(config: FinetuneConfig, device: torch.device) -> BeliefModel | None:
    """The run's belief (pretrained or fresh), checked against the benchmark before any env."""
    if not config.has_belief_model:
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
    if belief.needs_actions and cfg.action_dim != ACTION_DIM:
        raise ValueError(f"--belief-init {config.belief_init} takes {cfg.action_dim}-d actions; "
                         f"{config.benchmark} actions are {ACTION_DIM}-d")
    context = config.episodes_per_meta * config.max_steps + 1  # + the bootstrap state
    if context > cfg.max_context_len:
        raise ValueError(f"a meta-episode is {context} tokens, more than the belief's "
                         f"max_context_len {cfg.max_context_len}")
    return belief.eval()


def build_agent(belief: BeliefModel | None, ppo: PPOConfig | None = None, oracle: bool = False,
                oracle_noise: float = 0.0) -> ActorCritic:
    """The agent on the state and the belief's (mu, sigma), or (``oracle``) the hidden goal
    through the same input, seen with an error of std ``oracle_noise`` per meta-episode;
    ``ppo``'s preset (default: the default one) decides its std clamp and input normaliser."""
    ppo = ppo or PPOConfig()
    if oracle:
        extra = {"belief_dim": GOAL_DIM, "belief_input": "goal", "goal_noise": oracle_noise}
    else:
        extra = {"belief_dim": 0 if belief is None else belief.config.latent_dim}
    return ActorCritic(PolicyConfig(state_dim=STATE_DIM, action_dim=ACTION_DIM,
                                    normalize_belief=ppo.normalize_belief,
                                    belief_smoothing=ppo.belief_smoothing,
                                    std_range=ppo.std_range or None, **extra))


def episode_stats(rollout: Rollout, episodes_per_meta: int) -> dict:
    """Return and success per episode, their means, the last episode's, and per task."""
    returns, succeeded = rollout.episode_returns(episodes_per_meta)  # (n_H, N)
    stats = {"return": float(returns.mean()), "success": float(succeeded.mean()),
             "final_return": float(returns[-1].mean()),
             "final_success": float(succeeded[-1].mean())}
    per_task: dict[str, list[float]] = {}
    for k, task in enumerate(rollout.tasks):
        per_task.setdefault(task, []).append(float(succeeded[:, k].mean()))
    stats["task_success"] = {t: float(np.mean(v)) for t, v in sorted(per_task.items())}
    return stats


# ================================================================================================
# The run: its tasks, checkpoints and resume, the experience dataset, the loop, logging.
# ================================================================================================

def experience_settings(config: FinetuneConfig) -> dict:
    """What ``RUN/experience``'s ``craft_collection.json`` says of how it was recorded."""
    return {"source": "craft finetune", "benchmark": config.benchmark,
            "belief": config.belief, "belief_mode": config.belief_mode,
            "seed": config.seed, "episodes_per_meta": config.episodes_per_meta,
            "max_steps": config.max_steps,
            "total_meta_episodes": config.updates * config.num_envs,
            "collect_flags": "(written by craft finetune: resume the run instead)",
            "observation_note": "observation.state has the goal (dims 36-38) zeroed; "
                                "observation.goal is privileged and never a model input"}


def check_resumable(run: Path, config: FinetuneConfig) -> None:
    if last_checkpoint(run) is None:
        raise ValueError(f"{run} has no checkpoint to resume from")
    check_same_settings(run, config.to_json(), RESUME_IDENTITY, RESUME_BEFORE)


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


def cache_dtype(config: FinetuneConfig, belief: BeliefModel | None,
                resumed: bool) -> torch.dtype | None:
    """The belief step's cache dtype of the run's rollouts and evaluations. ``auto`` is timed
    once, when the run starts (``kv_dtype``); a resumed run keeps what it chose then
    (config.json's ``belief_kv_dtype_chosen``), so that a run's numbers do not change dtype
    where it moved to another machine."""
    if resumed and config.belief_kv_dtype == "auto":
        chosen = json.loads((config.out / "config.json").read_text()).get(
            "belief_kv_dtype_chosen")
        if chosen is not None:
            return kv_dtype(chosen)
    return kv_dtype(config.belief_kv_dtype, belief, config.num_envs,
                    config.episodes_per_meta * config.max_steps)


def evaluate_agent(config: FinetuneConfig, eval_envs: dict[str, MetaVectorEnv],
                   agent: ActorCritic, belief: BeliefModel | None, device: torch.device,
                   dtype: torch.dtype | None) -> dict:
    """``craft evaluate``'s evaluation on :func:`evaluation_tasks`: one meta-episode per
    variation, mean action, nothing learned; the same variations and resets every time, so that
    the curves compare checkpoints, not draws. Keys ``eval_{train,test}_{metric}``."""
    tasks = evaluation_tasks(config)
    if "all" not in eval_envs:
        meta_episodes = sum(len(t.variations) for t in tasks)
        eval_envs["all"] = make_vector_env(
            tasks, num_envs=min(config.num_envs, meta_episodes), workers=config.env_workers,
            episodes_per_meta=config.episodes_per_meta, max_steps=config.max_steps,
            seed=config.seed + 10_000, backend=config.backend, ray_address=config.ray_address)
    summary = evaluate_policy(eval_envs["all"], tasks, agent, belief, device,
                              config.eval_variations, config.seed + 10_000,
                              dtype, config.step_groups)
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
    agent = build_agent(belief, config.ppo, oracle=config.belief == ORACLE,
                        oracle_noise=config.oracle_noise).to(device)
    learner = Learner(
        agent=agent, optimizer=torch.optim.Adam(agent.parameters(), lr=config.ppo.lr,
                                                eps=config.ppo.adam_eps),
        belief=belief,
        belief_optimizer=torch.optim.Adam(belief.parameters(), lr=config.elbo.lr)
        if config.learns_belief else None,
        scaler=ReturnScaler(config.ppo.gamma).to(device) if config.normalize_rewards else None,
        generator=torch.Generator().manual_seed(config.seed),
        rng=np.random.default_rng([config.seed, 2]))
    with_actions = belief is not None and belief.needs_actions
    buffer = MetaEpisodeBuffer(config.elbo.buffer_size,
                               config.episodes_per_meta * config.max_steps, with_actions,
                               config.max_steps,
                               with_goals=belief is not None and belief.goal_decoder is not None
                               ) if config.learns_belief else None
    dtype = cache_dtype(config, belief, resumed)  # timed before the environments start

    venv = make_vector_env(tasks, num_envs=config.num_envs, workers=config.env_workers,
                           episodes_per_meta=config.episodes_per_meta,
                           max_steps=config.max_steps, seed=config.seed,
                           backend=config.backend, ray_address=config.ray_address)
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
                "belief_kv_dtype_chosen": kv_dtype_name(dtype),
                "tasks": [t.name for t in tasks], "held_out": held_out})
        if learner.update >= config.updates:  # resumed a finished run: nothing to do
            return run
        experience = (Experience.open(run, experience_settings(config),
                                      learner.experience_meta_episodes)
                      if config.experience else None)
        if buffer is not None:
            rebuild_buffer(buffer, run, learner.experience_meta_episodes, with_actions)
        _train(config, run, learner, venv, eval_envs, buffer, experience, device, dtype)
    finally:
        venv.close()
        for env in eval_envs.values():
            env.close()
    return run


def _train(config: FinetuneConfig, run: Path, learner: Learner, venv: MetaVectorEnv,
           eval_envs: dict[str, MetaVectorEnv], buffer: MetaEpisodeBuffer | None,
           experience: Experience | None, device: torch.device,
           dtype: torch.dtype | None) -> None:
    start = learner.update
    log = MetricsLog(run / "metrics.jsonl", resume_step=start if config.resume else None)
    tb = open_tracker(run, config.wandb, purge_step=start if config.resume else None)
    belief, agent = learner.belief, learner.agent
    checkpoint_s = 0.0  # the last checkpoint's seconds, counted in the row after it
    actor = PolicyActor(agent, belief, device, dtype, sample=True)
    with FrameProgress(config.updates * config.frames_per_update, learner.frames,
                       config.episodes_per_meta * config.num_envs, config.show_progress,
                       "finetune") as bar:
        for update in range(start + 1, config.updates + 1):
            tick = time.perf_counter()
            actor.seed_goal_noise(config.seed, update)
            with torch_threads(1):
                rollout = play(venv, actor, step_groups=config.step_groups)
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
            agent.update_input_norms(torch.from_numpy(rollout.states).to(device),
                                     None if rollout.beliefs is None
                                     else torch.from_numpy(rollout.beliefs).to(device))
            ppo_s = time.perf_counter() - tick

            tick = time.perf_counter()
            if experience is not None:
                experience.append(rollout, config.episodes_per_meta)
            io_s = time.perf_counter() - tick
            final = update == config.updates
            if config.eval_every and (update % config.eval_every == 0 or final):
                record.update(evaluate_agent(config, eval_envs, agent, belief, device,
                                             dtype))

            seconds = rollout_s + elbo_s + ppo_s + io_s + checkpoint_s
            record.update(stats)
            record.update(losses)
            record.update({"sps": rollout.frames / seconds, "rollout_sps":
                           rollout.frames / rollout_s, "rollout_s": rollout_s, "elbo_s": elbo_s,
                           "ppo_s": ppo_s, "io_s": io_s, "checkpoint_s": checkpoint_s})
            # the update's row before its checkpoint: a run killed between the two resumes
            # from the checkpoint before, which drops the row and writes it again
            log.write(record)
            for k, v in record.items():  # against frames, as the paper's curves
                if isinstance(v, dict):
                    for task, x in v.items():
                        tb.add_scalar(f"{k}/{task}", x, record["frames"])
                elif k != "step":
                    tb.add_scalar(k, v, record["frames"])

            tick = time.perf_counter()
            learner.update, learner.frames = update, record["frames"]
            if update % config.checkpoint_every == 0 or final:
                if experience is not None:
                    learner.experience_meta_episodes = experience.commit(final)
                save_checkpoint(run, learner, venv)
            checkpoint_s = time.perf_counter() - tick  # in the next update's row
            bar.advance(rollout.frames, sps=record["sps"], success=stats["success"],
                        ret=stats["return"])
    tb.close()
