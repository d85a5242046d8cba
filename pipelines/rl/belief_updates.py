"""The belief's own online updates in ``craft finetune``: a FIFO buffer of the run's
meta-episodes and ELBO steps on windows drawn from it (the paper's Algorithm 1, before each PPO
update). Nothing of PPO reaches the belief: it learns from its ELBO alone."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from craft_data.benchmarks import ACTION_DIM, GOAL_DIM, STATE_DIM
from craft_data.contexts import ContextData, sample_windows
from craft_model import BeliefModel, scale_rewards
from pipelines.rl.rollout import Rollout
from pipelines.training import elbo_step, to_tensors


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


class MetaEpisodeBuffer:
    """The last ``capacity`` meta-episodes (FIFO), as a :class:`ContextData` to sample from.

    Slots are allocated once (their pages only as they fill); a context is one slot.
    """

    def __init__(self, capacity: int, frames: int, with_actions: bool,
                 episode_len: int, with_goals: bool = False) -> None:
        """``with_goals``: also keep each frame's hidden goal, for a belief that decodes it
        (beta_goal > 0: meta-training knows its tasks' goals, as pretraining did)."""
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
            else None,
            goals=np.zeros((capacity * frames, GOAL_DIM), np.float32) if with_goals else None)

    def add(self, states: np.ndarray, next_rewards: np.ndarray, actions: np.ndarray | None,
            task: str, goals: np.ndarray | None = None) -> None:
        """One meta-episode: states (T, S), next_rewards (T,), actions (T, A) as executed,
        goals (T, 3) where the buffer keeps them."""
        frames = slice(self.next * self.frames, (self.next + 1) * self.frames)
        self.data.states[frames] = states
        self.data.next_rewards[frames] = next_rewards
        if self.data.actions is not None:
            self.data.actions[frames] = actions
        if self.data.goals is not None:
            self.data.goals[frames] = goals
        self.data.context_tasks[self.next] = task
        self.next = (self.next + 1) % self.capacity
        self.filled = min(self.filled + 1, self.capacity)

    def add_rollout(self, rollout: Rollout) -> None:
        for k in range(rollout.rewards.shape[1]):
            self.add(rollout.states[:, k], rollout.rewards[:, k], rollout.executed[:, k],
                     rollout.tasks[k], rollout.goals[:, k])

    def sample(self, batch_size: int, context_len: int, rng: np.random.Generator):
        return sample_windows(self.data, np.arange(self.filled), batch_size, context_len, rng)


def set_normalization_from(belief: BeliefModel, rollout: Rollout) -> None:
    """A belief trained from scratch normalises with its first meta-episodes' statistics."""
    states = rollout.states.reshape(-1, STATE_DIM).astype(np.float64)
    rewards = rollout.rewards.reshape(-1).astype(np.float64)
    rewards = scale_rewards(torch.from_numpy(rewards), belief.config.reward_scale).numpy()
    belief.set_normalization(states.mean(0), states.std(0), rewards.mean(),
                             max(rewards.std(), 1e-6))


def elbo_updates(belief: BeliefModel, optimizer: torch.optim.Optimizer,
                 buffer: MetaEpisodeBuffer, config: ELBOConfig, rng: np.random.Generator,
                 device: torch.device) -> dict[str, float]:
    """``config.updates`` ELBO steps on meta-episodes drawn from the buffer."""
    totals: dict[str, float] = {}
    context_len = config.context_len or buffer.frames
    for _ in range(config.updates):
        batch = to_tensors(buffer.sample(config.batch_size, context_len, rng), device)
        for k, v in elbo_step(belief, optimizer, batch, device).items():
            totals[k] = totals.get(k, 0.0) + v / config.updates
    belief.eval()
    return totals
