"""``craft collect``: MetaWorld meta-episodes into a LeRobot v3.0 dataset, played by the
scripted policies, uniform random actions, or a trained agent (``policy`` a ``craft finetune``
run: :class:`AgentActor`).

Workers (separate processes) simulate meta-episodes and stage them; this process appends them
to the dataset in canonical order (task, variation, meta-episode), so the frames depend only on
the settings and the seed, never on ``workers``. See ``craft_data.collection_store`` for how a
killed collection resumes.

``backend="ray"``: the meta-episodes are cut into shards of consecutive ones, each a Ray task
that writes a finished LeRobot dataset on its worker and sends its files back; the shards are
kept as they arrive and merged with lerobot's aggregation into the dataset a local run gives
(``craft_data.shards``). Ray re-runs a shard whose worker died; a killed driver resumes with the
shards it has.
"""

from __future__ import annotations

import json
import multiprocessing
import shutil
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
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
from craft_data.collection_store import (
    SETTINGS_FILE,
    CollectionError,
    CollectionStore,
    collection_status,
    read_settings,
)
from craft_data.features import (
    ACTION,
    ACTION_NOISE,
    META_EPISODE_INDEX,
    REWARD,
    VARIATION_INDEX,
)
from craft_data.lerobot_io import (
    collection_features,
    create_dataset,
    save_episode_arrays,
    silence_lerobot_logging,
)
from craft_data.rollout import (
    POLICIES,
    MetaEpisodeSpec,
    relabel_draw,
    run_meta_episode,
    simulate_and_stage,
)
from craft_data.shards import (
    create_sharded,
    finished_shards,
    merge_shards,
    missing_ranges,
    pack_dataset,
    plan_shards,
    shard_build_dir,
    write_shard,
)
from craft_data.staging import load_staged
from pipelines.cluster import check_backend, init_ray
from pipelines.config_file import check_at_least
from pipelines.output_lock import locks_output
from pipelines.progress import FrameProgress
from pipelines.rl.checkpoints import POLICY_CONFIG, load_policy
from pipelines.rl.rollout import PolicyActor, torch_threads
from pipelines.run_dir import last_checkpoint

# Settings that decide a collection's content; a resume must match them exactly.
IDENTITY_FIELDS = ("benchmark", "split", "variations", "meta_episodes", "episodes_per_meta",
                   "max_steps", "noise", "policy", "record_actions", "seed", "relabel")
# What a collection made before a setting existed recorded nothing for: its value then.
IDENTITY_DEFAULTS = {"relabel": 0}


@dataclass
class CollectConfig:
    out: Path
    benchmark: str = "ML10"  # ML10, ML45, MT50, a task name (ML1) or several, comma-separated
    split: str = "train"  # train (test tasks stay out of pretraining), test or all
    variations: int = 50  # the first N of each task's 50 parametric variations
    meta_episodes: int = 1  # meta-episodes per variation
    episodes_per_meta: int = 10  # n_H: consecutive episodes on one variation
    max_steps: int = 500  # steps per episode (MetaWorld's horizon)
    noise: tuple[float, ...] = (0.0,)  # action-noise std per meta-episode, cycled
    policy: str = "scripted"  # scripted (sees the true goal), random, or a finetune run's agent
    record_actions: bool = True
    workers: int = 2
    seed: int = 0
    resume: bool = False
    commit_every_frames: int = 100_000  # how much written work a kill can cost (never re-run)
    repo_id: str = field(default="")
    backend: str = "local"  # local (worker processes) or ray (shards as Ray tasks)
    ray_address: str | None = None  # ray: auto, HOST:PORT, or None (a local instance)
    relabel: int = 0  # K: rewards under K other variations' goals of the same task and split

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.noise = tuple(float(x) for x in self.noise)
        for name in self.benchmark_names():
            validate_benchmark(name, self.split)
        names = self.benchmark_names()
        if len(names) > 1 and any(n in MULTI_TASK_BENCHMARKS for n in names):
            raise ValueError("a comma-separated --benchmark takes task names only, "
                             f"not {', '.join(MULTI_TASK_BENCHMARKS)}")
        if not 1 <= self.variations <= VARIATIONS_PER_TASK:
            raise ValueError(f"--variations must be in 1..{VARIATIONS_PER_TASK}, "
                             f"got {self.variations}")
        check_at_least(self, ("meta_episodes", "episodes_per_meta", "max_steps", "workers",
                              "commit_every_frames"),
                       flags={"commit_every_frames": "--commit-every"})
        if not self.noise:
            raise ValueError("--noise needs at least one value")
        if any(x < 0 or not np.isfinite(x) for x in self.noise):
            raise ValueError(f"--noise values must be finite and >= 0, got {list(self.noise)}")
        if self.policy not in POLICIES:
            agent_record(self.policy)  # refuses what is not a finetune run
        if not 0 <= self.relabel < self.variations:
            raise ValueError(f"--relabel must be in 0..{self.variations - 1} (other variations "
                             f"of a task among --variations {self.variations}), "
                             f"got {self.relabel}")
        check_backend(self.backend, self.ray_address)
        if not self.repo_id:
            self.repo_id = f"local/{self.out.name}"

    def benchmark_names(self) -> list[str]:
        return [n.strip() for n in self.benchmark.split(",")]

    def identity(self) -> dict:
        d = asdict(self)
        d["noise"] = list(self.noise)
        return {k: d[k] for k in IDENTITY_FIELDS}

    def flags(self) -> str:
        """The ``craft collect`` flags that reproduce this collection (OUT and --workers aside)."""
        noise = ",".join(f"{x:g}" for x in self.noise)
        flags = (f"--benchmark {self.benchmark} --split {self.split} --variations {self.variations}"
                 f" --meta-episodes {self.meta_episodes} --episodes-per-meta "
                 f"{self.episodes_per_meta} --max-steps {self.max_steps} --noise {noise}"
                 f" --policy {self.policy} --seed {self.seed}")
        if not self.record_actions:
            flags += " --no-actions"
        if self.relabel:
            flags += f" --relabel {self.relabel}"
        return flags

    def backend_flags(self) -> str:
        """What a resume must add to :meth:`flags`: a collection continues on its backend."""
        if self.backend == "local":
            return ""
        return " --backend ray" + (f" --ray-address {self.ray_address}"
                                   if self.ray_address else "")


@dataclass(frozen=True)
class CollectResult:
    root: Path
    meta_episodes: int  # written by this call (0 if it was already complete)
    frames: int
    seconds: float

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


# -- a trained agent as the actor ---------------------------------------------------------------

# the agents loaded in this process, by run: a worker plays many meta-episodes of one
_AGENTS: dict[str, PolicyActor] = {}


class AgentActor:
    """A ``craft finetune`` run's last policy, with its belief frozen, playing
    ``craft collect``'s meta-episodes (``craft_data.rollout.StepActor``): its mean action at
    the state with the goal zeroed, to which the collection's ``--noise`` is added; its belief
    stepped on the states, rewards and executed actions as in training (an oracle's agent reads
    the goal, as it was trained to). Pickled as its run's path, loaded once per process.

        collect(CollectConfig(out, benchmark="reach-v3", policy="runs/none-s0", noise=(0.5,)))
    """

    def __init__(self, run: str | Path) -> None:
        self.run = str(run)

    def _actor(self) -> PolicyActor:
        if self.run not in _AGENTS:
            device = torch.device("cpu")
            _AGENTS[self.run] = PolicyActor(*load_policy(Path(self.run), device), device)
        return _AGENTS[self.run]

    def begin(self, seed: int) -> None:
        self._actor().begin(1, [seed])  # a noisy oracle's goal error comes from the seed

    def act(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        with torch_threads(1):  # one environment: the worker's own core
            return self._actor().act(state[None], goal[None].astype(np.float32)).action[0]

    def observe(self, reward: float, episode_end: bool, executed: np.ndarray) -> None:
        self._actor().observe(np.array([reward], np.float32), np.array([episode_end]),
                              executed[None])


def agent_record(run: str) -> dict:
    """What a collection records of the agent at ``run`` (its checkpoint, belief, training); a
    ValueError if ``run`` is neither a policy name nor a finetune run."""
    checkpoint = last_checkpoint(Path(run))
    if checkpoint is None or not (checkpoint / POLICY_CONFIG).exists():
        raise ValueError(f"--policy {run!r} is neither {' nor '.join(POLICIES)} nor a craft "
                         "finetune run (no checkpoints/last with a policy)")
    config_file = Path(run) / "config.json"
    trained = json.loads(config_file.read_text()) if config_file.exists() else {}
    return {"checkpoint": checkpoint.name,
            **{k: trained[k] for k in ("belief", "belief_mode", "benchmark", "frames", "seed")
               if k in trained}}


def agent_of(config: CollectConfig) -> AgentActor | None:
    return None if config.policy in POLICIES else AgentActor(config.policy)


def meta_episode_specs(config: CollectConfig, tasks: list[TaskVariations]) -> list[MetaEpisodeSpec]:
    """Every meta-episode of the collection, in canonical order."""
    specs = []
    for task in tasks:
        # relabels come from this task's variations of this split only: a train collection
        # never carries a test variation's goal
        covered = {task.first_variation_index + v: variation
                   for v, variation in enumerate(task.variations)}
        for v, variation in enumerate(task.variations):
            variation_index = task.first_variation_index + v
            for m in range(config.meta_episodes):
                index = len(specs)
                relabels = tuple(
                    (r, covered[r]) for r in relabel_draw(config.seed, task.name, variation_index,
                                                          m, list(covered), config.relabel)
                ) if config.relabel else ()
                specs.append(MetaEpisodeSpec(
                    index=index, task_name=task.name,
                    variation_index=variation_index, meta_episode=m,
                    task=variation, episodes=config.episodes_per_meta,
                    max_steps=config.max_steps, noise=config.noise[index % len(config.noise)],
                    policy=config.policy, seed=config.seed, relabels=relabels))
    return specs


def load_tasks(config: CollectConfig) -> list[TaskVariations]:
    tasks = []
    for name in config.benchmark_names():
        tasks += load_benchmark(name, config.split, config.variations, config.seed)
    return tasks


def collection_settings(config: CollectConfig, tasks: list[TaskVariations]) -> dict:
    """What ``meta/craft_collection.json`` records: the identity plus what it implies."""
    return {
        **config.identity(),
        "tasks": {t.name: t.split for t in tasks},
        "total_meta_episodes": len(tasks) * config.variations * config.meta_episodes,
        "collect_flags": config.flags(),
        **({"agent": agent_record(config.policy)} if config.policy not in POLICIES else {}),
        "observation_note": "observation.state has the goal (dims 36-38) zeroed; "
                            "observation.goal is privileged and never a model input",
        **({"relabel_note": f"next.reward_relabel: the reward of each step under the goals of "
                            f"{config.relabel} other variations of the same task and split "
                            "(variation_index_relabel, observation.goal_relabel), by the env's "
                            "own evaluate_state with _target_pos set to that goal"}
           if config.relabel else {}),
    }


def _split_episodes(spec: MetaEpisodeSpec, arrays: dict[str, np.ndarray],
                    record_actions: bool) -> list[dict[str, np.ndarray]]:
    n = len(arrays[REWARD])
    arrays = dict(arrays)
    if not record_actions:
        arrays.pop(ACTION)
    arrays[VARIATION_INDEX] = np.full(n, spec.variation_index, np.int64)
    arrays[META_EPISODE_INDEX] = np.full(n, spec.index, np.int64)
    arrays[ACTION_NOISE] = np.full(n, spec.noise, np.float32)
    arrays.pop("frame_index")
    steps = spec.max_steps
    return [{k: v[e * steps:(e + 1) * steps] for k, v in arrays.items()}
            for e in range(spec.episodes)]


def open_store(config: CollectConfig, tasks: list[TaskVariations]) -> CollectionStore | None:
    """Create the collection, or recover it for ``--resume`` (None: it is already complete).

    Every refusal happens before anything is written.
    """
    settings = collection_settings(config, tasks)
    building = config.out.with_name(f".{config.out.name}.craft-creating")
    if not config.out.exists():
        shutil.rmtree(building, ignore_errors=True)  # a collection killed while being created
        features = collection_features(STATE_DIM, ACTION_DIM, config.record_actions,
                                       relabel=config.relabel)
        return CollectionStore.create(config.out, config.repo_id, features, settings,
                                      config.commit_every_frames)
    if check_existing(config, settings):
        return None
    return CollectionStore.recover(config.out, config.repo_id, config.commit_every_frames)


def check_existing(config: CollectConfig, settings: dict) -> bool:
    """Refuse an existing OUT that is another collection, one not asked to ``--resume``, or
    one started on the other backend; True: it is already complete."""
    existing = read_settings(config.out)
    if existing is None:
        raise CollectionError(f"{config.out} exists and is not a craft collection; "
                              "choose another OUT")
    if not config.resume:
        raise CollectionError(f"{config.out} exists; pass --resume to continue that collection, "
                              "or choose another OUT")
    differing = [k for k in (*IDENTITY_FIELDS, "tasks", "agent")
                 if existing.get(k, IDENTITY_DEFAULTS.get(k)) != settings.get(k)]
    if differing:
        shown = ", ".join(f"{k} {existing.get(k)!r} (asked {settings.get(k)!r})"
                          for k in differing)
        raise CollectionError(f"{config.out} was collected with other settings: {shown}")
    status = collection_status(config.out)
    if status.complete:
        return True
    if status.backend != config.backend:
        raise CollectionError(f"{config.out} was started with --backend {status.backend}; "
                              f"resume it with --backend {status.backend}")
    return False


@locks_output
def collect(config: CollectConfig, show_progress: bool = True) -> CollectResult:
    """Run (or resume) a collection; return what this call wrote."""
    silence_lerobot_logging()
    tasks = load_tasks(config)
    if config.backend == "ray":
        return collect_on_ray(config, tasks, show_progress)
    specs = meta_episode_specs(config, tasks)  # may refuse (--relabel): before any writing
    store = open_store(config, tasks)
    if store is None:
        return CollectResult(config.out, 0, 0, 0.0)
    frames_per_meta = config.episodes_per_meta * config.max_steps
    start = time.perf_counter()
    first = store.written
    if first == len(specs):  # killed after the last append, before the clean-up
        store.complete()
        return CollectResult(config.out, 0, 0, 0.0)

    staged = store.staged()
    agent = agent_of(config)
    context = multiprocessing.get_context("spawn")  # no inherited torch/lerobot state in workers
    with ProcessPoolExecutor(config.workers, mp_context=context) as pool, FrameProgress(
        total_frames=len(specs) * frames_per_meta, done_frames=first * frames_per_meta,
        episodes_per_item=config.episodes_per_meta, enabled=show_progress,
        description="collect",
    ) as progress:
        futures: dict[int, Future] = {
            s.index: pool.submit(simulate_and_stage, config.out, s, agent)
            for s in specs[first:] if s.index not in staged
        }
        for spec in specs[first:]:
            if spec.index in futures:
                futures.pop(spec.index).result()
            arrays = load_staged(config.out, spec.index)
            store.append(spec.index, spec.task_name,
                         _split_episodes(spec, arrays, config.record_actions),
                         final=spec.index == len(specs) - 1)
            progress.advance(frames_per_meta)
    seconds = time.perf_counter() - start
    written = len(specs) - first
    return CollectResult(config.out, written, written * frames_per_meta, seconds)


# -- --backend ray: shards as Ray tasks ---------------------------------------------------------

SHARD_RETRIES = 3  # a shard lost with its worker (killed, node gone) runs again, this often
SHARDS_PER_WORKER = 2  # a shard costs ~0.5 s to merge; 2 per worker keep them finishing together


def shard_count(config: CollectConfig, remaining: int) -> int:
    """How many shards the remaining meta-episodes make: none of much more than ``--commit-every``
    frames (a shard is what a kill can cost, as a commit is locally), and a few per worker."""
    frames = remaining * config.episodes_per_meta * config.max_steps
    return max(-(-frames // config.commit_every_frames), SHARDS_PER_WORKER * config.workers)


def collect_shard(specs: list[MetaEpisodeSpec], record_actions: bool, repo_id: str,
                  relabel: int = 0, agent: AgentActor | None = None) -> dict[str, bytes]:
    """Ray task: ``specs`` (consecutive meta-episodes) as a finished LeRobot dataset, built in
    a temporary directory of the worker's machine and returned as its files' bytes."""
    silence_lerobot_logging()
    with shard_build_dir() as tmp:
        root = tmp / "shard"
        dataset = create_dataset(root, repo_id,
                                 collection_features(STATE_DIM, ACTION_DIM, record_actions,
                                                     relabel=relabel))
        for spec in specs:
            for columns in _split_episodes(spec, run_meta_episode(spec, agent), record_actions):
                save_episode_arrays(dataset, spec.task_name, columns)
        dataset.finalize()
        return pack_dataset(root)


def collect_on_ray(config: CollectConfig, tasks: list[TaskVariations],
                   show_progress: bool) -> CollectResult:
    """Run (or resume) the collection as shards on Ray; the shards already finished on disk are
    not run again. At most ``workers`` shards run at a time."""
    settings = collection_settings(config, tasks)
    if config.out.exists() and check_existing(config, settings):
        return CollectResult(config.out, 0, 0, 0.0)
    specs = meta_episode_specs(config, tasks)
    frames_per_meta = config.episodes_per_meta * config.max_steps
    gaps = missing_ranges(finished_shards(config.out), len(specs))
    remaining = sum(end - start for start, end in gaps)
    queue = plan_shards(gaps, shard_count(config, remaining))
    start = time.perf_counter()
    ray = init_ray(config.ray_address) if queue else None  # refused before OUT is written
    if not config.out.exists():
        create_sharded(config.out, config.repo_id,
                       collection_features(STATE_DIM, ACTION_DIM, config.record_actions,
                                           relabel=config.relabel),
                       SETTINGS_FILE, settings)
    if queue:
        agent = agent_of(config)
        run_shard = ray.remote(num_cpus=1, max_retries=SHARD_RETRIES)(collect_shard)
        with FrameProgress(
            total_frames=len(specs) * frames_per_meta,
            done_frames=(len(specs) - remaining) * frames_per_meta,
            episodes_per_item=config.episodes_per_meta, enabled=show_progress,
            description="collect",
        ) as progress:
            pending: dict = {}
            while queue or pending:
                while queue and len(pending) < config.workers:
                    first, end = queue.pop(0)
                    ref = run_shard.remote(specs[first:end], config.record_actions,
                                           config.repo_id, config.relabel, agent)
                    pending[ref] = (first, end)
                (ref,), _ = ray.wait(list(pending), num_returns=1)
                first, end = pending.pop(ref)
                write_shard(config.out, first, end, ray.get(ref))
                for _ in range(first, end):
                    progress.advance(frames_per_meta)
    merge_shards(config.out, config.repo_id, len(specs))
    return CollectResult(config.out, remaining, remaining * frames_per_meta,
                         time.perf_counter() - start)
