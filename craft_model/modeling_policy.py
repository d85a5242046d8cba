"""The PPO agent: a Gaussian actor and a critic on the state and, for meta-RL, the belief.

Both networks embed the normalised state (64) and the belief's (mu, sigma) (64), concatenate,
and run [256, 256] tanh layers (the paper's table). The belief comes in detached: no policy
gradient reaches the belief model (the paper's gradient isolation).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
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


def smoothed_belief[B](previous: B | None, belief: B, smoothing: float) -> B:
    """One step of the belief input that ``PolicyConfig.belief_smoothing`` asks for:
    b_t = a b_{t-1} + (1 - a) (mu_t, sigma_t), and b_0 the first belief (``previous`` None).
    Tensors and numpy arrays alike; whoever steps the belief keeps ``previous``.

        b = smoothed_belief(b, belief_now, agent.config.belief_smoothing)
    """
    return belief if previous is None else smoothing * previous + (1 - smoothing) * belief


def _check_belief_input(config: PolicyConfig, belief: Tensor | None) -> None:
    if (belief is None) != (config.belief_dim == 0):
        raise ValueError("this policy was built "
                         + ("without" if config.belief_dim == 0 else "with") + " a belief input")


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
            self.belief_embed = nn.Sequential(_layer(config.input_dim,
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


def _std(log_std: Tensor, config: PolicyConfig) -> Tensor:
    std = log_std.exp()
    return std if config.std_range is None else std.clamp(*config.std_range)


class ActorCritic(nn.Module):
    """``act`` samples, ``evaluate`` scores stored actions; inputs are raw states and the
    belief's concatenated (mu, sigma), or the goal for an oracle (None without either)."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.state_norm = RunningNorm(config.state_dim)
        self.belief_norm = (RunningNorm(config.input_dim)
                            if config.normalize_belief and config.belief_dim else None)
        self.actor = _Trunk(config, config.action_dim, out_gain=0.01)
        self.critic = _Trunk(config, 1, out_gain=1.0)
        self.log_std = nn.Parameter(torch.full((config.action_dim,), config.init_log_std))

    def _inputs(self, state: Tensor, belief: Tensor | None) -> tuple[Tensor, Tensor | None]:
        _check_belief_input(self.config, belief)
        if belief is not None:
            belief = belief.detach()
            if self.belief_norm is not None:
                belief = self.belief_norm(belief)
        return self.state_norm(state), belief

    @torch.no_grad()
    def update_input_norms(self, states: Tensor, beliefs: Tensor | None) -> None:
        """The running statistics of the inputs, after an update on them (so that the update
        saw the inputs the rollout acted on)."""
        self.state_norm.update(states)
        if self.belief_norm is not None and beliefs is not None:
            self.belief_norm.update(beliefs)

    def distribution(self, state: Tensor, belief: Tensor | None
                     ) -> torch.distributions.Normal:
        s, b = self._inputs(state, belief)
        return torch.distributions.Normal(self.actor(s, b), _std(self.log_std, self.config))

    def value(self, state: Tensor, belief: Tensor | None) -> Tensor:
        s, b = self._inputs(state, belief)
        return self.critic(s, b).squeeze(-1)

    def rollout_policy(self) -> RolloutPolicy:
        """What acts in a rollout: this agent as it is now, for the steps until its next
        update (see :class:`RolloutPolicy`)."""
        return RolloutPolicy(self)

    def evaluate(self, state: Tensor, belief: Tensor | None, action: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor]:
        """(log-prob, entropy, value) of stored actions, with gradients."""
        dist = self.distribution(state, belief)
        return dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.value(state, belief)


class RolloutPolicy:
    """``ActorCritic``'s actor and critic as they are at its creation, for acting: (action,
    log-prob, value) in one pass, the two networks side by side.

    A rollout calls the agent once per step for a handful of environments, where the cost is
    the number of kernels, not their size. Here the state is normalised once, the actor's and
    the critic's layers of each depth are one block-diagonal matrix (one matmul and one tanh
    for both), and the Gaussian is written out without ``torch.distributions``' checks. The
    numbers are the agent's (up to float summation order). It copies the weights and the
    normaliser's statistics: make a new one after each update.

        policy = agent.rollout_policy()               # at the start of a rollout
        action, logprob, value = policy.act(state, belief)
    """

    def __init__(self, agent: ActorCritic) -> None:
        self.config = agent.config
        norm = agent.state_norm
        with torch.no_grad():
            self.state_mean = norm.mean.float()
            self.state_std = torch.sqrt(norm.var.float() + norm.eps)
            self.clip = norm.clip
            self.belief_mean = self.belief_std = None
            if agent.belief_norm is not None:
                self.belief_mean = agent.belief_norm.mean.float()
                self.belief_std = torch.sqrt(agent.belief_norm.var.float()
                                             + agent.belief_norm.eps)
            first, hidden = zip(*(self._layers(t) for t in (agent.actor, agent.critic)),
                                strict=True)
            # depth 0: both trunks' embeddings read the same input [state, belief]
            self.weights = [torch.cat([w for w, _ in first])]
            self.biases = [torch.cat([b for _, b in first])]
            for pair in zip(*hidden, strict=True):  # deeper: block-diagonal actor | critic
                self.weights.append(torch.block_diag(*(w for w, _ in pair)))
                self.biases.append(torch.cat([b for _, b in pair]))
            self.std = _std(agent.log_std.detach(), agent.config)
            self.log_std = self.std.log()

    def _layers(self, trunk: _Trunk) -> tuple[tuple[Tensor, Tensor], list[tuple[Tensor, Tensor]]]:
        """The trunk's embedding as one (weight, bias) over [state, belief], then its layers."""
        embeds = [trunk.state_embed[0]]
        if trunk.belief_embed is not None:
            embeds.append(trunk.belief_embed[0])
        weight = torch.block_diag(*(m.weight for m in embeds))
        bias = torch.cat([m.bias for m in embeds])
        layers = [(m.weight.detach(), m.bias.detach()) for m in trunk.net
                  if isinstance(m, nn.Linear)]
        return (weight, bias), layers

    @torch.no_grad()
    def act(self, state: Tensor, belief: Tensor | None, deterministic: bool = False
            ) -> tuple[Tensor, Tensor, Tensor]:
        """(action, log-prob, value) at raw states (B, S) and beliefs (B, 2L) or None; the
        env clips the action to its bounds."""
        _check_belief_input(self.config, belief)
        h = ((state - self.state_mean) / self.state_std).clamp(-self.clip, self.clip)
        if belief is not None:
            if self.belief_mean is not None:
                belief = ((belief - self.belief_mean) / self.belief_std).clamp(-self.clip,
                                                                              self.clip)
            h = torch.cat([h, belief], dim=-1)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = F.linear(h, weight, bias)
            if i < last:
                h = torch.tanh(h)
        mean, value = h[:, :self.config.action_dim], h[:, self.config.action_dim]
        action = mean if deterministic else mean + self.std * torch.randn_like(mean)
        logprob = (-0.5 * ((action - mean) / self.std).pow(2) - self.log_std
                   - _LOG_SQRT_2PI).sum(-1)
        return action, logprob, value
