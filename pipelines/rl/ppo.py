"""PPO's algorithmic pieces, kept apart from the rollout plumbing so they can be checked by hand.

Meta-RL with Bayes-adaptive meta-episodes (the paper's Section 5.1): the return is optimised over
the whole meta-episode H+ = n_H x H. An episode end inside a meta-episode is not terminal (the
task, and the belief, carry on); the end of a meta-episode is a truncation, bootstrapped with the
value of the state it stopped in (unlike cleanrl, which treats every end as terminal).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from craft_model.modeling_policy import ActorCritic, RunningNorm
from pipelines.rl.rollout import Rollout

VALUE_LOSSES = ("mse", "clipped_huber")
# What the paper's table leaves open, as two named presets (``--ppo preset=NAME``). The default
# is "sdvt", the better of the two in the learning check (docs/learning_check.md).
PPO_PRESETS: dict[str, dict] = {
    # this project's first settings: 2 epochs as VariBAD's MuJoCo configs
    # (lmzintgraf/varibad, config/mujoco), an unclipped squared-error value loss and Adam eps
    # 1e-5 as cleanrl's ppo_continuous_action, the std free, the belief input raw
    "craft": {"update_epochs": 2, "value_loss": "mse", "adam_eps": 1e-5, "std_range": (),
              "normalize_belief": False},
    # SDVT's ML-10 configs (suyoung-lee/SDVT, config/ml10/args_ml10_VariBAD.py and
    # args_ml10_SDVT.py): 5 epochs, the clipped Huber value loss, Adam eps 1e-8, the std
    # clamped to [0.5, 1.5], the latent normalised as the state is
    "sdvt": {"update_epochs": 5, "value_loss": "clipped_huber", "adam_eps": 1e-8,
             "std_range": (0.5, 1.5), "normalize_belief": True},
}


@dataclass
class PPOConfig:
    """The paper's PPO settings (Table "... RL Hyperparameters"), plus what it leaves open:
    the fields after ``num_minibatches`` left None take ``preset``'s values."""

    preset: str = "sdvt"
    lr: float = 7e-4
    gamma: float = 0.99
    gae_lambda: float = 0.9  # the table's tau
    clip: float = 0.1
    entropy_coef: float = 1e-3
    num_minibatches: int = 10
    update_epochs: int | None = None
    value_loss: str | None = None  # mse, or clipped_huber (clipped by ``clip`` around V_old)
    adam_eps: float | None = None
    std_range: tuple[float, ...] | None = None  # the action std clamped to (low, high); ()
    normalize_belief: bool | None = None  # the belief input through a running normaliser
    # the belief input as a moving average over a meta-episode's steps, b_t = a b_{t-1} +
    # (1 - a) (mu_t, sigma_t) (PolicyConfig.belief_smoothing; 0: the belief as it is)
    belief_smoothing: float = 0.0
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True

    def __post_init__(self) -> None:
        if self.preset not in PPO_PRESETS:
            raise ValueError(f"unknown PPO preset {self.preset!r}; valid: "
                             f"{', '.join(PPO_PRESETS)}")
        for name, value in PPO_PRESETS[self.preset].items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        self.std_range = tuple(self.std_range)
        if self.std_range and not (len(self.std_range) == 2
                                   and 0 < self.std_range[0] <= self.std_range[1]):
            raise ValueError(f"PPO std_range must be () or (low, high) with 0 < low <= high, "
                             f"got {self.std_range}")
        if self.value_loss not in VALUE_LOSSES:
            raise ValueError(f"PPO value_loss must be one of {', '.join(VALUE_LOSSES)}, got "
                             f"{self.value_loss!r}")
        for name in ("lr", "clip", "num_minibatches", "update_epochs", "max_grad_norm",
                     "adam_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PPO {name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.belief_smoothing < 1:
            raise ValueError(f"PPO belief_smoothing must be in [0, 1), got "
                             f"{self.belief_smoothing}")
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"PPO {name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("entropy_coef", "value_coef"):
            if getattr(self, name) < 0:
                raise ValueError(f"PPO {name} must be >= 0, got {getattr(self, name)}")


def generalized_advantages(rewards: Tensor, values: Tensor, next_values: Tensor,
                           terminated: Tensor, truncated: Tensor, gamma: float, lam: float
                           ) -> tuple[Tensor, Tensor]:
    """GAE(lambda) over a rollout of T steps and N environments, all tensors (T, N).

    ``next_values[t]`` is V(s_{t+1}) of the state that step t reached, also where the rollout
    was cut there (``truncated``: bootstrap with it, but do not carry advantages across);
    ``terminated`` steps reached a true end, worth 0. Returns (advantages, returns).
    """
    not_terminal = 1.0 - terminated.float()
    carry = not_terminal * (1.0 - truncated.float())  # advantage flows back through step t
    deltas = rewards + gamma * not_terminal * next_values - values
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * lam * carry[t] * running
        advantages[t] = running
    return advantages, advantages + values


def value_loss(new_values: Tensor, old_values: Tensor | None, returns: Tensor,
               config: PPOConfig) -> Tensor:
    """``mse``: 0.5 (V - R)^2. ``clipped_huber`` (VariBAD's and SDVT's): the larger of the
    Huber losses of V and of V_old + clip(V - V_old, +-clip), halved."""
    if config.value_loss == "mse":
        return 0.5 * (new_values - returns).pow(2).mean()
    if old_values is None:
        raise ValueError("the clipped value loss needs the rollout's values (old_values)")
    clipped = old_values + (new_values - old_values).clamp(-config.clip, config.clip)
    return 0.5 * torch.max(F.smooth_l1_loss(new_values, returns, reduction="none"),
                           F.smooth_l1_loss(clipped, returns, reduction="none")).mean()


def ppo_losses(new_logprob: Tensor, old_logprob: Tensor, advantages: Tensor, new_values: Tensor,
               returns: Tensor, entropy: Tensor, config: PPOConfig,
               old_values: Tensor | None = None) -> dict[str, Tensor]:
    """The clipped surrogate, the value loss and the entropy bonus of one minibatch
    (``old_values``: the rollout's V, for the clipped value loss)."""
    if config.normalize_advantages and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    ratio = torch.exp(new_logprob - old_logprob)
    surrogate = torch.max(-advantages * ratio,
                          -advantages * ratio.clamp(1 - config.clip, 1 + config.clip))
    policy_loss = surrogate.mean()
    v_loss = value_loss(new_values, old_values, returns, config)
    entropy_bonus = entropy.mean()
    loss = policy_loss + config.value_coef * v_loss - config.entropy_coef * entropy_bonus
    with torch.no_grad():
        clip_fraction = ((ratio - 1).abs() > config.clip).float().mean()
        approx_kl = ((ratio - 1) - (new_logprob - old_logprob)).mean()
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": v_loss,
            "entropy": entropy_bonus, "clip_fraction": clip_fraction, "approx_kl": approx_kl}


class ReturnScaler(nn.Module):
    """Rewards divided by the running std of the discounted return (gymnasium's
    ``NormalizeReward``, per rollout): PPO's value targets stay O(1) whatever a task pays.

    >>> scaler = ReturnScaler(gamma=0.99); scaled = scaler(rewards)  # (T, N), one meta-episode
    """

    def __init__(self, gamma: float) -> None:
        super().__init__()
        self.gamma = gamma
        self.returns = RunningNorm(1)

    @torch.no_grad()
    def forward(self, rewards: Tensor) -> Tensor:
        running = torch.zeros_like(rewards[0], dtype=torch.float64)
        discounted = torch.empty_like(rewards, dtype=torch.float64)
        for t in range(rewards.shape[0]):  # the return restarts with each meta-episode
            running = self.gamma * running + rewards[t]
            discounted[t] = running
        self.returns.update(discounted.reshape(-1, 1))
        return (rewards / torch.sqrt(self.returns.var + 1e-8)).to(rewards.dtype)


def ppo_update(agent: ActorCritic, optimizer: torch.optim.Optimizer, config: PPOConfig,
               states: Tensor, beliefs: Tensor | None, actions: Tensor, logprobs: Tensor,
               advantages: Tensor, returns: Tensor, generator: torch.Generator | None = None,
               old_values: Tensor | None = None) -> dict[str, float]:
    """``update_epochs`` passes over the flattened rollout in ``num_minibatches`` minibatches.

    Inputs are (M, ...) with M = T x N samples; ``beliefs`` are the (mu, sigma) the policy
    acted on, detached: the PPO loss has no path into the belief model. Returns the means of
    the loss terms over all minibatches.
    """
    samples = states.shape[0]
    totals: dict[str, float] = {}
    count = 0
    for _ in range(config.update_epochs):
        order = torch.randperm(samples, generator=generator, device="cpu").to(states.device)
        for idx in order.chunk(config.num_minibatches):
            belief = None if beliefs is None else beliefs[idx].detach()
            new_logprob, entropy, value = agent.evaluate(states[idx], belief, actions[idx])
            losses = ppo_losses(new_logprob, logprobs[idx], advantages[idx], value,
                                returns[idx], entropy, config,
                                None if old_values is None else old_values[idx])
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            nn.utils.clip_grad_norm_(agent.parameters(), config.max_grad_norm)
            optimizer.step()
            for k, v in losses.items():
                totals[k] = totals.get(k, 0.0) + float(v.detach())
            count += 1
    return {k: v / count for k, v in totals.items()}


def ppo_step(agent: ActorCritic, optimizer: torch.optim.Optimizer, rollout: Rollout,
             scaler: ReturnScaler | None, config: PPOConfig, device: torch.device,
             generator: torch.Generator) -> dict[str, float]:
    """One PPO update on a learner's meta-episode: GAE over it (truncated at its end, episode
    ends inside neither terminal nor truncations), then the clipped PPO epochs."""
    def tensor(x: np.ndarray) -> Tensor:
        return torch.from_numpy(x).to(device)

    rewards = tensor(rollout.rewards)
    if scaler is not None:
        rewards = scaler(rewards)
    values = tensor(rollout.values)
    next_values = torch.cat([values[1:], tensor(rollout.bootstrap_value)[None]])
    truncated = torch.zeros_like(rewards, dtype=torch.bool)
    truncated[-1] = True
    advantages, returns = generalized_advantages(
        rewards, values, next_values, torch.zeros_like(truncated), truncated,
        config.gamma, config.gae_lambda)
    T, N = rewards.shape
    beliefs = None if rollout.beliefs is None else tensor(rollout.beliefs).reshape(T * N, -1)
    return ppo_update(agent, optimizer, config, tensor(rollout.states).reshape(T * N, -1),
                      beliefs, tensor(rollout.actions).reshape(T * N, -1),
                      tensor(rollout.logprobs).reshape(-1), advantages.reshape(-1),
                      returns.reshape(-1), generator, values.reshape(-1))
