"""``craft pretrain``: offline ELBO pretraining of a belief model on LeRobot datasets.

Read top to bottom: the config, the data (contexts, held-out variations, statistics), the
model and optimiser, the training loop, then checkpoints and evaluation.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from craft_data.contexts import (
    DEFAULT_REWARD_KEY,
    DEFAULT_STATE_KEY,
    Batch,
    ContextData,
    Normalization,
    load_contexts,
    sample_windows,
)
from craft_model import MODEL_TYPES, BeliefModel, build_belief, load_belief, save_belief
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

TRAINER_STATE = "trainer_state.pt"
# Settings a resumed run must share with the run it continues (steps may grow).
RESUME_IDENTITY = ("datasets", "belief", "batch_size", "context_len", "lr", "val_fraction",
                   "seed", "state_key", "reward_key", "decode", "model")


@dataclass
class PretrainConfig:
    datasets: list[str]  # local LeRobot directories or hub repo ids, mixed
    out: Path  # the run directory
    belief: str = "craft"  # craft, craft-sd, gru or varibad
    steps: int = 2000  # optimiser updates
    batch_size: int = 10  # contexts per update
    context_len: int | None = None  # tokens per window; None: a whole meta-episode
    lr: float = 1e-3  # Adam, the paper's
    device: str = "auto"  # auto (CUDA with bf16 autocast when present), cpu, cuda, cuda:1
    val_fraction: float = 0.1  # share of task variations held out
    seed: int = 0
    resume: bool = False
    state_key: str = DEFAULT_STATE_KEY
    reward_key: str = DEFAULT_REWARD_KEY
    decode: str = "next"  # next (the paper's ELBO) or all (VariBAD's: past and future rewards)
    log_every: int = 10
    checkpoint_every: int = 500
    val_windows: int = 20  # fixed validation windows scored at each checkpoint
    model: dict = field(default_factory=dict)  # belief config overrides, e.g. {"d_model": 128}
    show_progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.datasets = [str(d) for d in self.datasets]
        if not self.datasets:
            raise ValueError("pretrain needs at least one DATASET")
        if self.belief not in MODEL_TYPES:
            raise ValueError(f"unknown --belief {self.belief!r}; valid: {', '.join(MODEL_TYPES)}")
        for name in ("steps", "batch_size", "log_every", "checkpoint_every", "val_windows"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, "
                                 f"got {getattr(self, name)}")
        if self.context_len is not None and self.context_len < 2:
            raise ValueError(f"--context-len must be at least 2, got {self.context_len}")
        if not self.lr > 0:
            raise ValueError(f"--lr must be positive, got {self.lr}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        if self.decode not in ("next", "all"):
            raise ValueError(f"--decode must be next or all, got {self.decode!r}")
        resolve_device(self.device)

    def to_json(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        d.pop("show_progress")
        return d


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"unknown --device {name!r}: {e}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available here")
    return device


# -- data ----------------------------------------------------------------------------------------

def to_tensors(batch: Batch, device: torch.device) -> dict[str, torch.Tensor]:
    """A numpy window batch as the belief's ``elbo`` input, on ``device``."""
    tensors = {
        "states": torch.from_numpy(batch.states), "next_rewards":
        torch.from_numpy(batch.next_rewards.astype(np.float32, copy=False)),
        "resets": torch.from_numpy(batch.resets), "valid": torch.from_numpy(batch.valid),
        "target_mask": torch.from_numpy(batch.target_mask),
    }
    if batch.actions is not None:
        tensors["actions"] = torch.from_numpy(batch.actions)
    return {k: v.to(device, non_blocking=True) for k, v in tensors.items()}


def needs_actions(belief_name: str) -> bool:
    return belief_name in ("craft-sd", "varibad")


@dataclass
class PretrainData:
    data: ContextData
    train: np.ndarray  # context indices
    val: np.ndarray
    norm: Normalization
    context_len: int


def prepare_data(config: PretrainConfig) -> PretrainData:
    data = load_contexts(config.datasets, config.state_key, config.reward_key,
                         with_actions=needs_actions(config.belief), with_goals=True)
    train, val = data.split_by_group(config.val_fraction, config.seed)
    if len(train) == 0:
        raise ValueError("no training contexts left after holding out validation variations")
    context_len = config.context_len or data.max_context_len
    return PretrainData(data, train, val, Normalization.of(data, train), context_len)


# -- model ---------------------------------------------------------------------------------------

def build_model(config: PretrainConfig, prepared: PretrainData) -> BeliefModel:
    data, norm = prepared.data, prepared.norm
    overrides = {"decode": config.decode, **config.model}
    belief = build_belief(config.belief, state_dim=data.state_dim,
                          action_dim=data.action_dim or 0, state_mean=norm.state_mean,
                          state_std=norm.state_std, reward_mean=norm.reward_mean,
                          reward_std=norm.reward_std, **overrides)
    limit = belief.config.max_context_len
    if prepared.context_len > limit:
        raise ValueError(f"contexts of {prepared.context_len} tokens are longer than the "
                         f"{config.belief} model allows ({limit}); pass --context-len <= {limit}")
    return belief


# -- training ------------------------------------------------------------------------------------

def train_step(belief: BeliefModel, optimizer: torch.optim.Optimizer,
               batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, float]:
    """One ELBO update; bf16 autocast on CUDA."""
    belief.train()
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
        losses = belief.elbo(batch)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    optimizer.step()
    return {k: float(v.detach()) for k, v in losses.items()}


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
    torch_state = torch.get_rng_state()
    torch.manual_seed(seed)  # the ELBO samples beliefs: the same draws every evaluation
    for start in range(0, windows, batch_size):
        size = min(batch_size, windows - start)
        batch = to_tensors(sample_windows(prepared.data, prepared.val, size,
                                          prepared.context_len, rng), device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            losses = belief.elbo(batch)
        for k, v in losses.items():
            totals[k] = totals.get(k, 0.0) + float(v) * size
        n += size
    torch.set_rng_state(torch_state)
    return {k: v / n for k, v in totals.items()}


def save_checkpoint(run: Path, belief: BeliefModel, optimizer: torch.optim.Optimizer, step: int,
                    rng: np.random.Generator) -> Path:
    tmp = new_checkpoint_dir(run, step)
    save_belief(belief, tmp)
    torch.save({"step": step, "optimizer": optimizer.state_dict(),
                "numpy_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state()},
               tmp / TRAINER_STATE)
    return publish_checkpoint(run, tmp, step)


def restore(run: Path, config: PretrainConfig, device: torch.device):
    """(belief, trainer state) of the run's last checkpoint, for ``--resume``."""
    checkpoint = last_checkpoint(run)
    if checkpoint is None:
        raise ValueError(f"{run} has no checkpoint to resume from")
    check_same_settings(run, config.to_json(), RESUME_IDENTITY)
    belief = load_belief(checkpoint, expected_type=config.belief, device=device)
    # our own file, written by this code: tensors and plain containers only
    state = torch.load(checkpoint / TRAINER_STATE, map_location="cpu", weights_only=True)
    return belief, state


def pretrain(config: PretrainConfig) -> Path:
    """Train (or continue) a belief model; return the run directory."""
    run = config.out
    device = resolve_device(config.device)
    refuse_existing(run, config.resume)
    prepared = prepare_data(config)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    resumed = config.resume and last_checkpoint(run) is not None
    if resumed:
        belief, state = restore(run, config, device)
        optimizer = torch.optim.Adam(belief.parameters(), lr=config.lr)
        optimizer.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        start_step = int(state["step"])
    else:
        belief = build_model(config, prepared).to(device)
        optimizer = torch.optim.Adam(belief.parameters(), lr=config.lr)
        start_step = 0
        run.mkdir(parents=True, exist_ok=True)
        write_json(run / "config.json", {
            **config.to_json(), "model_config": dataclasses.asdict(belief.config),
            "data": {"frames": len(prepared.data.states), "contexts": prepared.data.num_contexts,
                     "train_contexts": len(prepared.train), "val_contexts": len(prepared.val),
                     "context_len": prepared.context_len,
                     "tasks": sorted(set(prepared.data.context_tasks))},
            "device": str(device),
        })
    log = MetricsLog(run / "metrics.jsonl", resume_step=start_step if resumed else None)
    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(run / "tensorboard"), purge_step=start_step if resumed else None)

    tokens = 0
    tick = time.perf_counter()
    with StepProgress(config.steps, start_step, config.show_progress, "pretrain") as bar:
        for step in range(start_step + 1, config.steps + 1):
            window = sample_windows(prepared.data, prepared.train, config.batch_size,
                                    prepared.context_len, rng)
            losses = train_step(belief, optimizer, to_tensors(window, device), device)
            tokens += int(window.valid.sum())
            if step % config.log_every == 0 or step == config.steps:
                elapsed = time.perf_counter() - tick
                record = {"step": step, **losses, "tokens_per_s": tokens / max(elapsed, 1e-9)}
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
                val = validation_losses(belief, prepared, config.val_windows, config.seed,
                                        device, config.batch_size)
                if val is not None:
                    log.write({"step": step, **{f"val_{k}": v for k, v in val.items()}})
                    for k, v in val.items():
                        tb.add_scalar(f"val/{k}", v, step)
                save_checkpoint(run, belief, optimizer, step, rng)
    tb.close()
    write_json(run / "eval.json", evaluate(belief, prepared, config, device))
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
