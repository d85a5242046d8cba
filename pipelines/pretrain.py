"""``craft pretrain``: offline ELBO pretraining of a belief model on LeRobot datasets.

Read top to bottom: the config, the data (contexts, held-out variations, statistics), the
model and optimiser, the training loop, then checkpoints and evaluation.

Under ``torchrun --nproc-per-node N`` the same command trains one model on N processes
(DistributedDataParallel, see ``pipelines.distributed``): ``--batch-size`` contexts per process
and step, each process drawing its own contexts (its sampler seeded from (seed, rank)), the
gradients averaged, so every process holds the same weights after each step. Rank 0 alone
writes the run directory (config.json records ``world_size``), and its checkpoints are those
of a single-process run plus each rank's random-number state, so ``--resume`` with the same
number of processes continues exactly where the run stopped.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from craft_data.contexts import (
    Batch,
    ContextData,
    Normalization,
    load_contexts,
    sample_windows,
)
from craft_data.features import OBS_GOAL, OBS_STATE, REWARD, REWARD_RELABEL
from craft_data.frames import read_info, read_tasks
from craft_data.hub import resolve_dataset
from craft_model import (
    MODEL_TYPES,
    BeliefModel,
    build_belief,
    load_belief,
    needs_actions,
    save_belief,
    scale_rewards,
)
from pipelines.config_file import check_at_least
from pipelines.distributed import Ranks, weights_digest
from pipelines.output_lock import locks_output
from pipelines.probe import probe_beliefs
from pipelines.progress import StepProgress
from pipelines.run_dir import (
    MetricsLog,
    check_same_settings,
    last_checkpoint,
    new_checkpoint_dir,
    publish_checkpoint,
    refuse_existing,
    write_json,
)
from pipelines.seen_tasks import pretraining_record
from pipelines.tracking import open_tracker, require_wandb
from pipelines.training import TRAINER_STATE, elbo_step, resolve_device, to_tensors

# Settings a resumed run must share with the run it continues (steps may grow).
RESUME_IDENTITY = ("datasets", "belief", "batch_size", "context_len", "lr", "val_fraction",
                   "seed", "state_key", "reward_key", "decode", "model", "recipe", "relabel",
                   "lr_warmup", "goal_weight", "dataset_weights")
# what runs from before a setting existed trained with: the paper's ELBO, no relabels, a
# constant step size, no goal supervision
RESUME_BEFORE = {"recipe": "paper", "relabel": False, "lr_warmup": 0, "goal_weight": 0.0,
                 "dataset_weights": None}
# Named objectives, as belief config overrides applied before --decode and --model. "paper" is
# the paper's ELBO (each model's own defaults); "goal" is the measured recipe whose latent holds
# the hidden goal on held-out variations (docs/belief_recipe.md has the sweep behind it).
RECIPES: dict[str, dict] = {
    "paper": {},
    "goal": {"decode": "all", "reward_decoder_next_state": True, "beta_kl": 0.01},
}
# A recipe's architecture per model type, config overrides applied after RECIPES' (and before
# --decode and --model). Under "goal", CRAFT's reward tokens carry the state each reward was
# earned at, through an embedding as wide as the model, and its cross-attention reads keys and
# values from both streams: a belief that reads a wandering arm's rewards, where the paper's
# tokens (rho_t, reset_t) read almost nothing of them. Its latent, the GRU's and VariBAD's has
# 16 dimensions, not 5: with 5 none of them read ML-10's task across the episode reset as well
# as the states' own history does, with 16 each did, on every seed measured, and CRAFT and the
# GRU read a single task's goal as well or better. Each reads its rewards on the symlog scale:
# one normalisation then suits a random arm's rewards and a scripted arm's at once, where on the
# linear scale the scripted ones set it and a random arm's reach the belief 8 times compressed;
# every model read a random arm's goal beside scripted data better with it, and ML-10's task
# too (docs/belief_recipe.md). craft-sd was not measured: its own.
RECIPE_MODEL: dict[str, dict[str, dict]] = {
    "goal": {"craft": {"reward_state": True, "reward_embed_dim": 256, "cross_kv": "joint",
                       "latent_dim": 16, "reward_scale": "symlog"},
             "gru": {"latent_dim": 16, "reward_scale": "symlog"},
             "varibad": {"latent_dim": 16, "reward_scale": "symlog"}},
}
PAPER_LR = 1e-3  # the belief's Adam step size in the paper's table
# A recipe's step size per model type, where it is not the paper's. Under "goal", CRAFT at 1e-4
# and 3e-4 carried more of a held-out goal across the episode reset than at 1e-3 on each of 3
# pretraining seeds, and its attention no longer collapses onto a few slots; the GRU did best
# at 1e-3 (docs/belief_recipe.md). VariBAD and craft-sd were not measured: the paper's.
RECIPE_LR: dict[str, dict[str, float]] = {"goal": {"craft": 1e-4}}
# Under "goal", where the data allow it (relabelled rewards and the hidden goal in every dataset,
# as `craft collect --relabel K` writes them), the recipe also trains on the relabelled views
# and decodes each context's goal with this weight: together they gave the best carry-over of a
# held-out goal, on scripted and on random-policy meta-episodes (docs/belief_recipe.md).
RECIPE_GOAL_WEIGHT = 10.0


def default_lr(recipe: str, belief: str) -> float:
    """``--lr`` when not given: the recipe's step size for the model type."""
    return RECIPE_LR.get(recipe, {}).get(belief, PAPER_LR)


@dataclass
class PretrainConfig:
    datasets: list[str]  # local LeRobot directories or hub repo ids, mixed
    out: Path  # the run directory
    belief: str = "craft"  # craft, craft-sd, gru or varibad
    steps: int = 2000  # optimiser updates
    batch_size: int = 10  # contexts per update (per process under torchrun)
    context_len: int | None = None  # tokens per window; None: a whole meta-episode
    # also train on each context's relabelled views (datasets of craft collect --relabel K);
    # None: on under --recipe goal where every dataset has them (resolve_data_defaults)
    relabel: bool | None = None
    lr: float | None = None  # Adam; None: the recipe's for the model type (default_lr)
    # updates over which the step size rises linearly to lr (0: constant from the first, as the
    # paper); a transformer's attention can collapse onto a few slots under early large steps
    lr_warmup: int = 0
    device: str = "auto"  # auto (CUDA with bf16 autocast when present), cpu, cuda, cuda:1
    val_fraction: float = 0.1  # share of task variations held out
    seed: int = 0
    resume: bool = False
    state_key: str = OBS_STATE
    reward_key: str = REWARD
    # next (the paper's ELBO) or all (VariBAD's: past and future rewards); None: the model's
    # own default (varibad decodes all, as VariBAD does; the others next)
    decode: str | None = None
    log_every: int = 10
    checkpoint_every: int = 500
    val_windows: int = 20  # fixed validation windows scored at each checkpoint
    model: dict = field(default_factory=dict)  # belief config overrides, e.g. {"d_model": 128}
    wandb: bool = False  # also log the TensorBoard curves to Weights & Biases
    recipe: str = "goal"  # a key of RECIPES: "goal" (the measured recipe) or "paper"
    # > 0: also decode each context's hidden goal (observation.goal, privileged, in every
    # dataset) from the belief, with this weight beside the reward term's beta_reward (the
    # belief's beta_goal); nothing at finetune or evaluate time reads a goal. 0: unsupervised;
    # None: RECIPE_GOAL_WEIGHT where the relabels are on and every dataset has the goal, else 0
    goal_weight: float | None = None
    # the share of training windows each dataset gives, relative, one per dataset in order
    # (e.g. [1, 3]: a quarter from the first); None: every training meta-episode (and
    # relabelled view) equally likely, so each dataset gives its size's share
    dataset_weights: list[float] | None = None
    show_progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.datasets = [str(d) for d in self.datasets]
        if not self.datasets:
            raise ValueError("pretrain needs at least one DATASET")
        if self.belief not in MODEL_TYPES:
            raise ValueError(f"unknown --belief {self.belief!r}; valid: {', '.join(MODEL_TYPES)}")
        check_at_least(self, ("steps", "batch_size", "log_every", "checkpoint_every",
                              "val_windows"))
        check_at_least(self, ("context_len",), 2)
        if self.recipe not in RECIPES:
            raise ValueError(f"unknown --recipe {self.recipe!r}; valid: {', '.join(RECIPES)}")
        if self.lr is None:
            self.lr = default_lr(self.recipe, self.belief)
        if not self.lr > 0:
            raise ValueError(f"--lr must be positive, got {self.lr}")
        if self.goal_weight is not None and not self.goal_weight >= 0:
            raise ValueError(f"--goal-weight must be >= 0, got {self.goal_weight}")
        if self.goal_weight and "beta_goal" in self.model:
            raise ValueError("give the goal's weight once: --goal-weight or --model beta_goal=")
        if self.dataset_weights is not None:
            self.dataset_weights = [float(w) for w in self.dataset_weights]
            if len(self.dataset_weights) != len(self.datasets):
                raise ValueError(f"--dataset-weights gives {len(self.dataset_weights)} weights "
                                 f"for {len(self.datasets)} datasets: give one per DATASET, "
                                 "in order")
            if not all(w > 0 for w in self.dataset_weights):
                raise ValueError("--dataset-weights must all be positive (leave a dataset out "
                                 f"to give it none), got {self.dataset_weights}")
        if self.lr_warmup < 0:
            raise ValueError(f"--lr-warmup must be >= 0 updates, got {self.lr_warmup}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        if self.decode not in (None, "next", "all"):
            raise ValueError(f"--decode must be next or all, got {self.decode!r}")
        resolve_device(self.device)
        if self.wandb:
            require_wandb()

    def to_json(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        d.pop("show_progress")
        return d


def resolve_data_defaults(config: PretrainConfig) -> None:
    """Fill ``relabel`` and ``goal_weight`` where they were left to the recipe (None), in place.

    A resumed run keeps what it was trained with. A new run under ``--recipe goal`` trains on the
    relabelled views where every dataset carries them (and the rewards are ``next.reward``,
    theirs), and then decodes the goal with ``RECIPE_GOAL_WEIGHT`` where every dataset carries
    it too and ``--model beta_goal=`` does not set the weight; otherwise neither. ``--recipe
    paper`` is the paper's ELBO: neither."""
    if config.relabel is not None and config.goal_weight is not None:
        return
    saved = config.out / "config.json"
    if config.resume and last_checkpoint(config.out) is not None and saved.exists():
        trained = {**RESUME_BEFORE, **json.loads(saved.read_text())}
        relabel, goal_weight = trained["relabel"], trained["goal_weight"]
    else:
        features = [read_info(resolve_dataset(d))["features"] for d in config.datasets]
        relabel = config.relabel if config.relabel is not None else (
            config.recipe == "goal" and config.reward_key == REWARD
            and all(REWARD_RELABEL in f for f in features))
        goal_weight = (RECIPE_GOAL_WEIGHT if relabel and "beta_goal" not in config.model
                       and all(OBS_GOAL in f for f in features) else 0.0)
    if config.relabel is None:
        config.relabel = relabel
    if config.goal_weight is None:
        config.goal_weight = goal_weight


# -- data ----------------------------------------------------------------------------------------

@dataclass
class PretrainData:
    data: ContextData
    train: np.ndarray  # context indices
    val: np.ndarray
    norm: Normalization
    context_len: int
    # --relabel: the (context, view) pairs training windows come from (ContextData.views);
    # None: the training contexts with their own rewards
    train_views: tuple[np.ndarray, np.ndarray] | None = None
    # --dataset-weights: the probability of each training entry (context, or (context, view)
    # pair) giving a window; None: equally likely
    train_weights: np.ndarray | None = None

    def train_entries(self) -> np.ndarray:
        """The context of each training entry windows are drawn from."""
        return self.train if self.train_views is None else self.train_views[0]

    def train_windows(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """A batch of training windows; with relabels each (context, view) pair is equally
        likely within its dataset, so a context's own rewards are 1 in 1 + K of its windows."""
        if self.train_views is None:
            return sample_windows(self.data, self.train, batch_size, self.context_len, rng,
                                  weights=self.train_weights)
        contexts, views = self.train_views
        return sample_windows(self.data, contexts, batch_size, self.context_len, rng,
                              views=views, weights=self.train_weights)

    def window_shares(self) -> list[float]:
        """The share of training windows each dataset gives, in the datasets' order."""
        sources = self.data.context_sources[self.train_entries()]
        p = (np.full(len(sources), 1 / len(sources)) if self.train_weights is None
             else self.train_weights)
        return np.bincount(sources, weights=p, minlength=len(self.data.sources)).tolist()


def prepare_data(config: PretrainConfig) -> PretrainData:
    data = load_contexts(config.datasets, config.state_key, config.reward_key,
                         with_actions=needs_actions(config.belief, model_overrides(config)),
                         with_goals=True,
                         with_relabels=config.relabel)
    train, val = data.split_by_group(config.val_fraction, config.seed)
    if len(train) == 0:
        raise ValueError("no training contexts left after holding out validation variations")
    context_len = config.context_len or data.max_context_len
    # A relabelled view carrying a held-out variation's goal stays out of training, as that
    # variation's own contexts do. Validation scores the held-out contexts' own rewards only,
    # and the statistics are those of the training contexts' own rewards: relabels of the same
    # task have the same reward function, and so about the same scale.
    views = data.views(train, np.unique(data.context_groups[val])) if config.relabel else None
    norm = Normalization.of(data, train, reward_transform=reward_transform(config))
    prepared = PretrainData(data, train, val, norm, context_len, views)
    if config.dataset_weights is not None:
        prepared.train_weights = entry_weights(data.context_sources[prepared.train_entries()],
                                               config.dataset_weights, config.datasets)
    return prepared


def entry_weights(sources: np.ndarray, dataset_weights: list[float], datasets: list[str]
                  ) -> np.ndarray:
    """Each training entry's probability, from its dataset's index (``sources``): dataset d's
    entries share ``dataset_weights[d]`` of the total equally."""
    counts = np.bincount(sources, minlength=len(dataset_weights))
    empty = [datasets[d] for d in np.flatnonzero(counts == 0)]
    if empty:
        raise ValueError(f"--dataset-weights: {', '.join(empty)} has no training meta-episode "
                         "left after holding out validation variations")
    p = np.asarray(dataset_weights)[sources] / counts[sources]
    return p / p.sum()


def training_record(datasets: list[str]) -> dict:
    """What the belief is trained on, for the held-out checks of finetune and evaluate."""
    tasks_of = {d: set(read_tasks(resolve_dataset(d)).values()) for d in datasets}
    return pretraining_record(datasets, tasks_of)


# -- model ---------------------------------------------------------------------------------------

def model_overrides(config: PretrainConfig) -> dict:
    """The belief config fields this run sets: its recipe's (``RECIPES``, then
    ``RECIPE_MODEL`` for the model type), then ``--decode``, then ``--goal-weight``'s
    ``beta_goal``, then ``--model``."""
    goal = {"beta_goal": config.goal_weight} if config.goal_weight else {}
    return {**RECIPES[config.recipe], **RECIPE_MODEL.get(config.recipe, {}).get(config.belief, {}),
            **({} if config.decode is None else {"decode": config.decode}), **goal,
            **config.model}


def reward_transform(config: PretrainConfig) -> Callable[[np.ndarray], np.ndarray]:
    """The rewards' scale the run's model reads them on (its ``reward_scale``), as a function
    of numpy arrays for the normalisation statistics."""
    scale = model_overrides(config).get("reward_scale",
                                        MODEL_TYPES[config.belief][0].reward_scale)
    return lambda rewards: scale_rewards(torch.from_numpy(rewards), scale).numpy()


def build_model(config: PretrainConfig, prepared: PretrainData) -> BeliefModel:
    data, norm = prepared.data, prepared.norm
    overrides = model_overrides(config)
    goal_stats = {}
    if overrides.get("beta_goal", 0) > 0:
        if norm.goal_mean is None:
            missing = [d for d in config.datasets
                       if OBS_GOAL not in read_info(resolve_dataset(d))["features"]]
            raise ValueError(
                "--goal-weight decodes the hidden goal, which every training frame must carry: "
                + (f"{', '.join(missing)} has no {OBS_GOAL!r} column" if missing else
                   f"some training frames have no finite {OBS_GOAL!r}"))
        goal_stats = {"goal_mean": norm.goal_mean, "goal_std": norm.goal_std}
        overrides.setdefault("goal_dim", len(norm.goal_mean))
    belief = build_belief(config.belief, state_dim=data.state_dim,
                          action_dim=data.action_dim or 0, state_mean=norm.state_mean,
                          state_std=norm.state_std, reward_mean=norm.reward_mean,
                          reward_std=norm.reward_std, **goal_stats, **overrides)
    limit = belief.config.max_context_len
    if prepared.context_len > limit:
        raise ValueError(f"contexts of {prepared.context_len} tokens are longer than the "
                         f"{config.belief} model allows ({limit}); pass --context-len <= {limit}")
    return belief


# -- training ------------------------------------------------------------------------------------

class ElboObjective(nn.Module):
    """The belief's ELBO as a module's forward: DistributedDataParallel averages the gradients
    of what its wrapped module's forward computes, and a belief's forward is not its ELBO."""

    def __init__(self, belief: BeliefModel) -> None:
        super().__init__()
        self.belief = belief

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.belief.elbo(batch)


@torch.no_grad()
def validation_losses(belief: BeliefModel, prepared: PretrainData, windows: int, seed: int,
                      device: torch.device, batch_size: int) -> dict[str, float] | None:
    """The ELBO terms on fixed windows of the held-out variations (same windows every call)."""
    if len(prepared.val) == 0:
        return None
    belief.eval()
    rng = np.random.default_rng([seed, 1])
    totals: dict[str, float] = {}
    n = 0
    # the ELBO samples beliefs: the same draws every evaluation, and the training stream
    # (on the CPU and, where the model is, on the GPU) continues untouched afterwards
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        for start in range(0, windows, batch_size):
            size = min(batch_size, windows - start)
            batch = to_tensors(sample_windows(prepared.data, prepared.val, size,
                                              prepared.context_len, rng), device)
            with torch.autocast(device.type, dtype=torch.bfloat16,
                                enabled=device.type == "cuda"):
                losses = belief.elbo(batch)
            for k, v in losses.items():
                totals[k] = totals.get(k, 0.0) + float(v) * size
            n += size
    return {k: v / n for k, v in totals.items()}


def rng_state(rng: np.random.Generator, device: torch.device) -> dict:
    """This process's random-number state: the sampler's, torch's, and the GPU's on CUDA (where
    the ELBO draws its noise)."""
    state = {"numpy_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, rng: np.random.Generator, device: torch.device) -> None:
    rng.bit_generator.state = state["numpy_rng"]
    torch.set_rng_state(state["torch_rng"])
    if device.type == "cuda" and "cuda_rng" in state:
        torch.cuda.set_rng_state(state["cuda_rng"], device)


def save_checkpoint(run: Path, belief: BeliefModel, optimizer: torch.optim.Optimizer, step: int,
                    rng: np.random.Generator, device: torch.device,
                    ranks: list[dict] | None = None) -> Path:
    """The belief (unwrapped: the format of any run), optimiser, step and random state; with
    several processes also ``ranks``, each rank's random state and weights digest."""
    tmp = new_checkpoint_dir(run, step)
    save_belief(belief, tmp)
    state = {"step": step, "optimizer": optimizer.state_dict(), **rng_state(rng, device)}
    if ranks is not None:
        state.update(world_size=len(ranks), ranks=ranks)
    torch.save(state, tmp / TRAINER_STATE)
    return publish_checkpoint(run, tmp, step)


def warmed_lr(lr: float, warmup: int, step: int) -> float:
    """The step size of update ``step`` (1-based): lr * step / warmup up to ``warmup``, then lr.
    A function of the step alone, so that a resumed run takes the same steps."""
    return lr if warmup <= 0 else lr * min(1.0, step / warmup)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def restore(run: Path, config: PretrainConfig, device: torch.device, world_size: int = 1):
    """(belief, trainer state) of the run's last checkpoint, for ``--resume``."""
    checkpoint = last_checkpoint(run)
    if checkpoint is None:
        raise ValueError(f"{run} has no checkpoint to resume from")
    check_same_settings(run, config.to_json(), RESUME_IDENTITY, RESUME_BEFORE)
    # --batch-size is per process: another process count would be another run
    trained_by = json.loads((run / "config.json").read_text()).get("world_size", 1)
    if trained_by != world_size:
        how = ("without torchrun" if trained_by == 1
               else f"under torchrun --nproc-per-node {trained_by}")
        raise ValueError(f"{run} was trained by {trained_by} process(es), not {world_size} "
                         f"(the batch size is per process); resume it {how}")
    belief = load_belief(checkpoint, expected_type=config.belief, device=device)
    # our own file, written by this code: tensors and plain containers only
    state = torch.load(checkpoint / TRAINER_STATE, map_location="cpu", weights_only=True)
    return belief, state


@locks_output
def pretrain(config: PretrainConfig) -> Path:
    """Train (or continue) a belief model; return the run directory.

    Under torchrun every process calls this with the same config (see the module docstring);
    the process group lives as long as the call, and is destroyed also when it raises."""
    ranks = Ranks.from_env()
    device = ranks.device(resolve_device(config.device))
    with ranks.group(device):
        return _pretrain(config, ranks, device)


def _pretrain(config: PretrainConfig, ranks: Ranks, device: torch.device) -> Path:
    run = config.out
    refuse_existing(run, config.resume)
    resolve_data_defaults(config)
    prepared = prepare_data(config)
    torch.manual_seed(config.seed)  # the initial weights: the same on every rank
    rng = ranks.numpy_rng(config.seed)
    resumed = config.resume and last_checkpoint(run) is not None
    if resumed:
        belief, state = restore(run, config, device, ranks.world_size)
        optimizer = torch.optim.Adam(belief.parameters(), lr=config.lr)
        optimizer.load_state_dict(state["optimizer"])  # rank 0's: the same on every rank
        set_rng_state(state["ranks"][ranks.rank] if ranks.distributed else state, rng, device)
        start_step = int(state["step"])
    else:
        belief = build_model(config, prepared).to(device)
        belief.trained_on = training_record(config.datasets)
        optimizer = torch.optim.Adam(belief.parameters(), lr=config.lr)
        start_step = 0
        if ranks.distributed:  # each rank its own ELBO noise from here on
            torch.manual_seed(ranks.torch_seed(config.seed))
    ranks.barrier()  # every rank has looked at the run directory before rank 0 writes to it
    if not resumed and ranks.main:
        run.mkdir(parents=True, exist_ok=True)
        write_json(run / "config.json", {
            **config.to_json(), "model_config": dataclasses.asdict(belief.config),
            "data": {"frames": len(prepared.data.states), "contexts": prepared.data.num_contexts,
                     "train_contexts": len(prepared.train), "val_contexts": len(prepared.val),
                     "train_views": len(prepared.train) if prepared.train_views is None
                     else len(prepared.train_views[1]),
                     "context_len": prepared.context_len,
                     # in the datasets' order
                     "window_shares": [round(x, 6) for x in prepared.window_shares()],
                     "tasks": sorted(set(prepared.data.context_tasks))},
            "trained_on": belief.trained_on,
            "device": str(device), "world_size": ranks.world_size,
        })
    objective = ranks.wrap(ElboObjective(belief), device) if ranks.distributed else None
    log = tb = None
    if ranks.main:
        log = MetricsLog(run / "metrics.jsonl", resume_step=start_step if resumed else None)
        tb = open_tracker(run, config.wandb, purge_step=start_step if resumed else None)

    tokens = 0
    tick = time.perf_counter()
    with StepProgress(config.steps, start_step, config.show_progress and ranks.main,
                      "pretrain") as bar:
        for step in range(start_step + 1, config.steps + 1):
            window = prepared.train_windows(config.batch_size, rng)
            lr = warmed_lr(config.lr, config.lr_warmup, step)
            set_lr(optimizer, lr)
            losses = elbo_step(belief, optimizer, to_tensors(window, device), device,
                               objective)
            tokens += int(window.valid.sum())
            if step % config.log_every == 0 or step == config.steps:
                elapsed = time.perf_counter() - tick
                # the losses of the whole step (the mean over ranks), the tokens of all ranks
                mean = ranks.mean({**losses, "tokens": tokens}, device)
                all_tokens = mean.pop("tokens") * ranks.world_size
                record = {"step": step, **mean, "lr": lr,
                          "tokens_per_s": all_tokens / max(elapsed, 1e-9)}
                if ranks.main:
                    log.write(record)
                    for k, v in record.items():
                        if k != "step":
                            tb.add_scalar(f"train/{k}", v, step)
                bar.advance(1, **{k: record[k] for k in ("loss", "reward_mse", "kl",
                                                         "tokens_per_s")})
                tokens, tick = 0, time.perf_counter()
            else:
                bar.advance(1)
            if step % config.checkpoint_every == 0 or step == config.steps:
                # a collective (all ranks), then rank 0 alone: validation and the checkpoint
                states = None
                if ranks.distributed:
                    states = ranks.gather({**rng_state(rng, device),
                                           "weights_sha256": weights_digest(belief)})
                if ranks.main:
                    val = validation_losses(belief, prepared, config.val_windows, config.seed,
                                            device, config.batch_size)
                    if val is not None:
                        log.write({"step": step, **{f"val_{k}": v for k, v in val.items()}})
                        for k, v in val.items():
                            tb.add_scalar(f"val/{k}", v, step)
                    save_checkpoint(run, belief, optimizer, step, rng, device, states)
    if ranks.main:
        tb.close()
        # "step": the checkpoint these figures describe (craft push matches it)
        write_json(run / "eval.json", {"step": config.steps,
                                       **evaluate(belief, prepared, config, device)})
    return run


def evaluate(belief: BeliefModel, prepared: PretrainData, config: PretrainConfig,
             device: torch.device) -> dict:
    """``eval.json``: the validation split's ELBO terms and ``craft probe`` table."""
    val = prepared.data.select(prepared.val)
    result: dict = {"validation": validation_losses(belief, prepared, config.val_windows,
                                                    config.seed, device, config.batch_size),
                    "val_contexts": len(prepared.val),
                    "val_variations": len(np.unique(val.context_groups))}
    try:
        result["probe"] = probe_beliefs(belief, val, seed=config.seed)
    except ValueError as e:  # e.g. fewer than 2 held-out variations: say why, keep the rest
        result["probe"] = None
        result["probe_skipped"] = str(e)
    return result
