"""``craft evaluate``: score a run, or a reference agent, the way the paper reports it.

For each task of the split and each of its first ``variations`` variations, one meta-episode of
n_H episodes of H steps: the belief accumulates over the whole meta-episode (one context,
carried across the episode resets, new for the next meta-episode), the policy acts with its
mean action, nothing learns. Meta-episodes run ``num_envs`` at a time in worker processes
(:class:`MetaVectorEnv` with explicit assignments); the figures are those of
``pipelines.rl.scoring``, and do not depend on ``num_envs`` or ``workers``.

Three agents through the same code: ``policy`` (a ``craft finetune`` run), ``scripted``
(MetaWorld's scripted policies shown the hidden goal: an upper bound) and ``random`` (uniform
actions: a lower bound). ``official`` also runs ``metaworld.evaluation.metalearning_evaluation``
on the test split (``pipelines.rl.official``).

    from pipelines.config_file import check_at_least
from pipelines.rl.evaluate import EvaluateConfig, evaluate
    report = evaluate(EvaluateConfig(out="runs/ft/eval", run="runs/ft", variations=5))
    report["test"]["success"], report["tasks"]["reach-v3"]["return_std"]

REPORT_DIR gets ``report.json``, ``report.md`` (the paper's two tables with its CRAFT column
beside this run's, ``pipelines.rl.report``), ``meta_episodes.jsonl`` (every meta-episode's
per-episode returns and successes) and ``config.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from craft_data.benchmarks import (
    ACTION_DIM,
    MULTI_TASK_BENCHMARKS,
    STATE_DIM,
    VARIATIONS_PER_TASK,
    TaskVariations,
    load_benchmark,
    validate_benchmark,
)
from pipelines.cluster import check_backend, env_workers, make_vector_env
from pipelines.config_file import check_at_least
from pipelines.output_lock import locks_output
from pipelines.progress import FrameProgress
from pipelines.rl import ORACLE_LABEL
from pipelines.rl.checkpoints import (
    POLICY_CONFIG,
    POLICY_WEIGHTS,
    is_oracle,
    load_policy,
    reads_belief,
)
from pipelines.rl.official import METAWORLD_HORIZON, OfficialScale, official_evaluation
from pipelines.rl.report import format_report
from pipelines.rl.rollout import (
    Actor,
    PolicyActor,
    RandomActor,
    ScriptedActor,
    kv_dtype,
    kv_dtype_name,
    torch_threads,
)
from pipelines.rl.scoring import play_all, summarize, task_keys
from pipelines.run_dir import last_checkpoint, write_json
from pipelines.seen_tasks import check_held_out, checkpoint_record
from pipelines.tracking import log_report, require_wandb
from pipelines.training import TRAINER_STATE, resolve_device

AGENTS = ("policy", "scripted", "random")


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
    # the belief step's cache: bfloat16, float32, or auto (the faster here, timed first)
    belief_kv_dtype: str = "auto"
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
        check_at_least(self, ("episodes_per_meta", "max_steps", "num_envs", "step_groups"))
        check_at_least(self, ("workers",), 0)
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
        if self.run is not None and is_oracle(policy_meta(self.run)):
            raise ValueError(f"--official cannot score {self.run}, an {ORACLE_LABEL} run: it "
                             "reads the hidden goal, which metaworld's evaluation envs do not "
                             "show, and an oracle is an upper bound for research, never a "
                             "result to report as one")
        self.official_scale.within(self.run_config.get("episodes_per_meta",
                                                       self.episodes_per_meta))
        if self.max_steps > METAWORLD_HORIZON:
            raise ValueError(f"--official: metaworld's envs end every episode at "
                             f"{METAWORLD_HORIZON} steps; --max-steps {self.max_steps} is more")

    def benchmark_names(self) -> list[str]:
        return [n.strip() for n in self.benchmark.split(",")]

    @property
    def env_workers(self) -> int:
        return env_workers(self.workers, self.num_envs)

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
    if reads_belief(policy):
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


def policy_meta(run: Path) -> dict:
    """The run's last ``policy_config.json`` (``check_run`` has read it once)."""
    return json.loads((last_checkpoint(run) / POLICY_CONFIG).read_text())


def check_context(run: Path, tokens: int, what: str) -> None:
    checkpoint = last_checkpoint(run)
    policy = policy_meta(run)
    if reads_belief(policy):
        limit = _belief_meta(checkpoint).get("max_context_len", 0)
        if tokens > limit:
            raise ValueError(f"{what} is {tokens} tokens, more than {run}'s belief reads "
                             f"(max_context_len {limit})")


# -- the command --------------------------------------------------------------------------------

def make_actor(config: EvaluateConfig, device: torch.device) -> Actor:
    if config.agent == "scripted":
        return ScriptedActor()
    if config.agent == "random":
        return RandomActor()
    agent, belief = load_policy(config.run, device)
    return PolicyActor(agent, belief, device,
                       kv_dtype(config.belief_kv_dtype, belief, config.num_envs,
                                config.episodes_per_meta * config.max_steps))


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
    with make_vector_env(tasks, num_envs=num_envs, workers=min(config.env_workers, num_envs),
                         episodes_per_meta=config.episodes_per_meta,
                         max_steps=config.max_steps, seed=config.seed,
                         backend=config.backend, ray_address=config.ray_address) as venv:
        # REPORT_DIR only once the environments run: one that cannot start leaves nothing
        out.mkdir(parents=True, exist_ok=True)
        chosen = {"belief_kv_dtype_chosen": kv_dtype_name(getattr(actor, "kv_dtype", None))}
        write_json(out / "config.json", {**config.to_json(), "device": str(device), **chosen,
                                         "tasks": task_keys(tasks)})
        with FrameProgress(frames, 0, config.episodes_per_meta, config.show_progress,
                           "evaluate") as bar, torch_threads(1):
            results = play_all(venv, actor, tasks, config.variations, config.seed, bar,
                               config.step_groups)
    wall = time.perf_counter() - tick
    report = summarize(results)
    report["config"] = {**config.to_json(), "device": str(device), **chosen,
                        **checkpoint_info(config)}
    report["timing"] = {"frames": frames, "wall_s": wall, "frames_per_s": frames / wall}
    if held_out is not None:
        report["held_out"] = held_out
    if config.official:
        report["official"] = official_evaluation(actor, config.benchmark,
                                                 config.official_scale, config.max_steps,
                                                 config.seed, config.env_workers)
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
    if not reads_belief(policy_meta(config.run)):
        return None
    return check_held_out(checkpoint_record(checkpoint), tasks, config.allow_seen_tasks,
                          "craft evaluate")


def checkpoint_info(config: EvaluateConfig) -> dict:
    """Which checkpoint was scored, and after how many training frames."""
    if config.run is None:
        return {}
    checkpoint = last_checkpoint(config.run)
    info: dict = {"checkpoint": checkpoint.name}
    policy = policy_meta(config.run)
    if is_oracle(policy):
        info["oracle"] = True  # the hidden goal in place of a belief: an upper bound
        info["oracle_noise"] = policy.get("goal_noise", 0.0)
    if (checkpoint / TRAINER_STATE).is_file():
        state = torch.load(checkpoint / TRAINER_STATE, map_location="cpu", weights_only=True)
        info["trained_frames"] = int(state["frames"])
    return info


