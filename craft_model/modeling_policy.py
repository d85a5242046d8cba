"""The PPO agent: a Gaussian actor and a critic on the state and, for meta-RL, the belief.

Both networks embed the normalised state (64) and the belief's (mu, sigma) (64), concatenate,
and run [256, 256] tanh layers (the paper's table). The belief comes in detached: no policy
gradient reaches the belief model (the paper's gradient isolation).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from craft_model.configuration_policy import PolicyConfig


class RunningNorm(nn.Module):
    """Running mean and variance (Chan et al.'s parallel update), saved with the weights.

    >>> norm = RunningNorm(3); norm.update(torch.randn(100, 3)); y = norm(torch.randn(5, 3))
    """

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        super().__init__()
        self.clip, self.eps = clip, eps
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(eps, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        x = x.reshape(-1, self.mean.shape[0]).to(torch.float64)
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, total = batch_mean - self.mean, self.count + n
        self.mean += delta * n / total
        self.var.copy_((self.var * self.count + batch_var * n
                        + delta.pow(2) * self.count * n / total) / total)
        self.count.copy_(total)

    def forward(self, x: Tensor) -> Tensor:
        y = (x - self.mean.to(x.dtype)) / torch.sqrt(self.var.to(x.dtype) + self.eps)
        return y.clamp(-self.clip, self.clip)


_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _layer(i: int, o: int, gain: float = math.sqrt(2)) -> nn.Linear:
    layer = nn.Linear(i, o)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class _Trunk(nn.Module):
    def __init__(self, config: PolicyConfig, out_dim: int, out_gain: float) -> None:
        super().__init__()
        self.state_embed = nn.Sequential(_layer(config.state_dim, config.state_embed_dim),
                                         nn.Tanh())
        width = config.state_embed_dim
        self.belief_embed = None
        if config.belief_dim:
            self.belief_embed = nn.Sequential(_layer(2 * config.belief_dim,
                                                     config.belief_embed_dim), nn.Tanh())
            width += config.belief_embed_dim
        layers: list[nn.Module] = []
        for hidden in config.hidden_layers:
            layers += [_layer(width, hidden), nn.Tanh()]
            width = hidden
        layers.append(_layer(width, out_dim, out_gain))
        self.net = nn.Sequential(*layers)

    def forward(self, state: Tensor, belief: Tensor | None) -> Tensor:
        h = self.state_embed(state)
        if self.belief_embed is not None:
            h = torch.cat([h, self.belief_embed(belief)], dim=-1)
        return self.net(h)


class ActorCritic(nn.Module):
    """``act`` samples, ``evaluate`` scores stored actions; inputs are raw states and the
    belief's concatenated (mu, sigma) (or None without a belief)."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.state_norm = RunningNorm(config.state_dim)
        self.actor = _Trunk(config, config.action_dim, out_gain=0.01)
        self.critic = _Trunk(config, 1, out_gain=1.0)
        self.log_std = nn.Parameter(torch.full((config.action_dim,), config.init_log_std))

    def _inputs(self, state: Tensor, belief: Tensor | None) -> tuple[Tensor, Tensor | None]:
        if (belief is None) != (self.config.belief_dim == 0):
            raise ValueError("this policy was built "
                             + ("without" if self.config.belief_dim == 0 else "with")
                             + " a belief input")
        return self.state_norm(state), None if belief is None else belief.detach()

    def distribution(self, state: Tensor, belief: Tensor | None
                     ) -> torch.distributions.Normal:
        s, b = self._inputs(state, belief)
        return torch.distributions.Normal(self.actor(s, b), self.log_std.exp())

    def value(self, state: Tensor, belief: Tensor | None) -> Tensor:
        s, b = self._inputs(state, belief)
        return self.critic(s, b).squeeze(-1)

    @torch.no_grad()
    def act(self, state: Tensor, belief: Tensor | None, deterministic: bool = False
            ) -> tuple[Tensor, Tensor, Tensor]:
        """(action, log-prob, value); the env clips the action to its bounds. Called once per
        rollout step: the inputs are normalised once and the Gaussian written out, without
        ``torch.distributions``' argument checks (half the cost at a rollout's batch sizes)."""
        s, b = self._inputs(state, belief)
        mean = self.actor(s, b)
        std = self.log_std.exp()
        action = mean if deterministic else mean + std * torch.randn_like(mean)
        logprob = (-0.5 * ((action - mean) / std).pow(2) - self.log_std - _LOG_SQRT_2PI).sum(-1)
        return action, logprob, self.critic(s, b).squeeze(-1)

    def evaluate(self, state: Tensor, belief: Tensor | None, action: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor]:
        """(log-prob, entropy, value) of stored actions, with gradients."""
        dist = self.distribution(state, belief)
        return dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.value(state, belief)
