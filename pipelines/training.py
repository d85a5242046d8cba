"""What every training command shares: the device, a window batch as tensors, the trainer
state's file name, and the one ELBO update step (pretraining and finetune's online updates).

    device = resolve_device("auto")
    losses = elbo_step(belief, optimizer, to_tensors(window, device), device)
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from craft_data.contexts import Batch
from craft_model import BeliefModel

# A checkpoint's optimiser, step and random-number state (beside the weights): our own file,
# written by this code, loaded with ``weights_only=True``
TRAINER_STATE = "trainer_state.pt"


def resolve_device(name: str) -> torch.device:
    """``--device`` ``name`` (``auto``: CUDA where there is one); a ValueError for a device that
    does not parse or is not here."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise ValueError(f"unknown --device {name!r}: {e}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available here")
    return device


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
    if batch.goals is not None:
        tensors["goals"] = torch.from_numpy(batch.goals)
    return {k: v.to(device, non_blocking=True) for k, v in tensors.items()}


def elbo_step(belief: BeliefModel, optimizer: torch.optim.Optimizer,
              batch: dict[str, torch.Tensor], device: torch.device,
              objective: nn.Module | None = None) -> dict[str, float]:
    """One ELBO update; bf16 autocast on CUDA. ``objective`` computes the losses (a module
    around ``belief.elbo`` for DistributedDataParallel); default ``belief.elbo``."""
    belief.train()
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
        losses = (objective or belief.elbo)(batch)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    optimizer.step()
    return {k: float(v.detach()) for k, v in losses.items()}
