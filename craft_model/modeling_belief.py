"""What every belief model shares: token alignment, normalisation, decoders, ELBO, cache API.

Token alignment (``docs/alignment.md`` gives it with a worked table)
--------------------------------------------------------------------
A context is one meta-episode: consecutive episodes on one task, concatenated. Frame t of a
context holds the state s_t and (LeRobot framing) `next.reward` r_{t+1}. The *arrival reward*
of frame t is rho_t = r_t, the reward received on arriving at s_t; it is 0, with a reset flag,
at the first frame of every episode, and the first frame of a context is always treated as a
reset.

Output t of a model is the belief for acting at s_t. It sees exactly

    states s_0..s_t,  arrival rewards and reset flags rho_0..rho_{t-1}
    (varibad also: actions a_0..a_{t-1}, and rho_t, as VariBAD's own token; ``reward_lag``)

and nothing later: rho_t (= r_t) is the target of output t and enters output t + 1. Output 0 of
a context is the prior N(0, I). Output t >= 1 (CRAFT's h_{t-1}) is trained to decode the
transition t-1 -> t: f_r(s_{t-1}, b_t) -> r_t and, with a state decoder,
f_s(s_{t-1}, a_{t-1}, b_t) -> s_t. A pair that crosses an episode boundary is no transition and
is left out of the ELBO.

Rollouts call `step` once per frame, before acting (Algorithm 1: step, observe, update, act):

    cache = belief.start(n_envs)
    mu, std = belief.step(cache, s_t, r_t, is_first_frame_of_episode, a_prev)  # belief at s_t
    a_t = policy(s_t, mu, std)
    belief.clear(cache, meta_episode_done)  # new task: new context for those rows

where r_t is the reward of the action that led to s_t (ignored where is_first_frame).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from craft_model.configuration_belief import BeliefConfig

ELBO_KEYS = ("states", "next_rewards", "resets", "valid", "target_mask", "actions",
             "arrival_rewards", "goals")
# A statistic as a tensor, a numpy array, a list of floats or a float.
StatLike = Tensor | Sequence[float] | float
# Below this a state dimension counts as constant (e.g. MetaWorld's zeroed goal) and is only
# centred, so that a later non-zero value cannot blow up.
MIN_STD = 1e-6


def arrival_rewards(next_rewards: Tensor, resets: Tensor) -> Tensor:
    """Reward received on arriving at each frame's state, from the frames' `next.reward`.

    next_rewards: (B, T) r_{t+1} of frame t; resets: (B, T) bool, frame t starts an episode.
    Returns (B, T): 0 at resets and at t = 0, else next_rewards[:, t - 1].
    """
    if next_rewards.shape != resets.shape or next_rewards.dim() != 2:
        raise ValueError(
            f"next_rewards and resets must both be (B, T); got {tuple(next_rewards.shape)} "
            f"and {tuple(resets.shape)}"
        )
    shifted = F.pad(next_rewards[:, :-1], (1, 0))  # (B, T)
    return shifted.masked_fill(resets.bool(), 0.0)


def scale_rewards(rewards: Tensor, scale: str) -> Tensor:
    """Rewards on the scale a belief with ``reward_scale=scale`` reads and decodes them, before
    normalisation: ``"linear"`` r itself, ``"symlog"`` sign(r) log(1 + |r|). Its normalisation
    statistics are those of these values (``BeliefModel.set_normalization``).

        scale_rewards(torch.tensor([-9.0, 0.0, 9.0]), "symlog")  # tensor([-2.30, 0.00, 2.30])
    """
    if scale == "linear":
        return rewards
    if scale == "symlog":
        return torch.sign(rewards) * torch.log1p(rewards.abs())
    raise ValueError(f"unknown reward scale {scale!r}")


def unscale_rewards(scaled: Tensor, scale: str) -> Tensor:
    """The inverse of :func:`scale_rewards`."""
    if scale == "linear":
        return scaled
    if scale == "symlog":
        return torch.sign(scaled) * torch.expm1(scaled.abs())
    raise ValueError(f"unknown reward scale {scale!r}")


def mlp(in_dim: int, layers: Sequence[int], out_dim: int) -> nn.Sequential:
    modules: list[nn.Module] = []
    for width in layers:
        modules += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    modules.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*modules)


class RewardDecoder(nn.Module):
    """f_r(s_j, b) -> r_{j+1}, an MLP on the concatenation (CRAFT and the action-free GRU);
    f_r(s_j, s_{j+1}, b) with ``reward_decoder_next_state``."""

    def __init__(self, config: BeliefConfig):
        super().__init__()
        self.next_state = config.reward_decoder_next_state
        states = config.state_dim * (2 if self.next_state else 1)
        self.net = mlp(states + config.latent_dim, config.reward_decoder_layers, 1)

    def forward(self, belief: Tensor, state: Tensor, next_state: Tensor,
                action: Tensor | None) -> Tensor:
        parts = [state, next_state, belief] if self.next_state else [state, belief]
        return self.net(torch.cat(parts, dim=-1)).squeeze(-1)  # (...)


def gaussian_kl(mu: Tensor, logvar: Tensor, mu_p: Tensor, logvar_p: Tensor) -> Tensor:
    """KL(N(mu, exp(logvar)) || N(mu_p, exp(logvar_p))), summed over the last dimension."""
    return 0.5 * (logvar_p - logvar + (logvar.exp() + (mu - mu_p).pow(2)) / logvar_p.exp()
                  - 1.0).sum(-1)


class StateDecoder(nn.Module):
    """f_s(s_j, a_j, b) -> s_{j+1}, an MLP on the concatenation."""

    def __init__(self, config: BeliefConfig):
        super().__init__()
        in_dim = config.state_dim + config.action_dim + config.latent_dim
        self.net = mlp(in_dim, config.state_decoder_layers, config.state_dim)

    def forward(self, belief: Tensor, state: Tensor, action: Tensor) -> Tensor:
        return self.net(torch.cat([state, action, belief], dim=-1))  # (..., S)


@dataclass
class BeliefCache:
    """Incremental state of a batch of contexts.

    Every row is its own context: `lengths[b]` tokens of row b are cached, at positions
    0..lengths[b]-1, so rows may start new contexts (`clear`) at different times. Attention
    masks every cached slot at or beyond a row's length.
    """

    lengths: Tensor  # (B,) long

    @property
    def batch_size(self) -> int:
        return self.lengths.shape[0]


class BeliefModel(nn.Module):
    """Base class: see the module docstring for the alignment every subclass implements.

    Subclasses provide `_encode` (full pass), `_new_cache`, `_step` and `_clear_rows`, and may
    replace the decoders. Normalisation statistics are buffers, saved with the weights; all
    public methods take raw states and rewards.
    """

    config_class: type[BeliefConfig] = BeliefConfig
    uses_actions = False  # whether the encoder conditions on actions
    # output t has seen the arrival rewards rho_0..rho_{t - reward_lag}: 1 for CRAFT and the
    # GRU (rho_t is output t's target), 0 for VariBAD (its token at s_t carries r_t)
    reward_lag = 1
    # whether a step reads cached keys and values, stored in `start`'s kv_dtype (attention
    # models); a recurrent model's state stays in the model's dtype whatever it is given
    caches_keys_values = False
    reward_decoder_class: type[nn.Module] = RewardDecoder
    state_decoder_class: type[nn.Module] = StateDecoder

    def __init__(self, config: BeliefConfig):
        super().__init__()
        if type(config) is not self.config_class:
            raise ValueError(
                f"{type(self).__name__} needs a {self.config_class.__name__}, "
                f"got {type(config).__name__}"
            )
        self.config = config
        # the tasks (and their benchmark splits) it was trained on, saved with the checkpoint:
        # {"tasks": {name: [split, ...]}, "datasets": [...]}; None: not known
        self.trained_on: dict | None = None
        self.register_buffer("state_mean", torch.zeros(config.state_dim))
        self.register_buffer("state_std", torch.ones(config.state_dim))
        self.register_buffer("reward_mean", torch.zeros(()))
        self.register_buffer("reward_std", torch.ones(()))
        self.reward_decoder = self.reward_decoder_class(config)
        self.state_decoder = self.state_decoder_class(config) if config.decode_state else None
        self.goal_decoder = None
        if config.beta_goal > 0:
            # decodes (goal - goal_mean) / goal_std; the statistics are the training data's
            self.register_buffer("goal_mean", torch.zeros(config.goal_dim))
            self.register_buffer("goal_std", torch.ones(config.goal_dim))
            self.goal_decoder = mlp(config.latent_dim, config.goal_decoder_layers,
                                    config.goal_dim)

    @property
    def needs_actions(self) -> bool:
        """Whether its ELBO reads actions: as encoder input (``uses_actions``), or to decode
        the next state (``decode_state``); where not, its data needs no action column."""
        return self.uses_actions or self.config.decode_state

    @property
    def model_type(self) -> str:
        raise NotImplementedError

    # ---------------------------------------------------------------- normalisation

    @torch.no_grad()
    def set_normalization(self, state_mean: StatLike | None = None,
                          state_std: StatLike | None = None,
                          reward_mean: StatLike | None = None,
                          reward_std: StatLike | None = None,
                          goal_mean: StatLike | None = None,
                          goal_std: StatLike | None = None) -> None:
        """Set the statistics that map raw states and rewards to the model's inputs (and raw
        goals to its goal decoder's targets). The reward's are those of the rewards on the
        model's ``reward_scale`` (``scale_rewards(r, config.reward_scale)``), r's own for the
        default ``"linear"``.

        Array-likes (tensors, numpy arrays, lists); any left None keeps its value. State
        stats are (S,), reward stats scalars, goal stats (goal_dim,) and only for a model with
        a goal decoder. Standard deviations below 1e-6 (constant dimensions such as MetaWorld's
        zeroed goal) are replaced by 1.
        """
        S, G = self.config.state_dim, self.config.goal_dim
        for name, value, shape in (("state_mean", state_mean, (S,)),
                                   ("state_std", state_std, (S,)),
                                   ("reward_mean", reward_mean, ()),
                                   ("reward_std", reward_std, ()),
                                   ("goal_mean", goal_mean, (G,)),
                                   ("goal_std", goal_std, (G,))):
            if value is None:
                continue
            if name.startswith("goal") and self.goal_decoder is None:
                raise ValueError(f"{name} is for a model that decodes the goal (beta_goal > 0)")
            buf = getattr(self, name)
            t = torch.as_tensor(value, dtype=torch.float64).reshape(-1 if shape else ())
            if tuple(t.shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
            if not torch.isfinite(t).all():
                raise ValueError(f"{name} must be finite")
            if name.endswith("_std"):
                if (t < 0).any():
                    raise ValueError(f"{name} must be >= 0")
                t = torch.where(t < MIN_STD, torch.ones_like(t), t)
            buf.copy_(t.to(buf))

    def normalize_states(self, states: Tensor) -> Tensor:
        """States as the model reads them: standardised by the pretraining statistics."""
        return (states - self.state_mean) / self.state_std

    def normalize_rewards(self, rewards: Tensor) -> Tensor:
        """Raw rewards as the model reads them: on its reward scale, then standardised."""
        return (scale_rewards(rewards, self.config.reward_scale) - self.reward_mean) \
            / self.reward_std

    def reward_target(self, rewards: Tensor) -> Tensor:
        """What the reward decoder is trained to output for raw rewards (``reward_targets``)."""
        if self.config.reward_targets == "raw":
            return rewards
        return self.normalize_rewards(rewards)

    def reward_from_target(self, targets: Tensor) -> Tensor:
        """Raw rewards from the reward decoder's scale: the inverse of ``reward_target``."""
        if self.config.reward_targets == "raw":
            return targets
        return unscale_rewards(targets * self.reward_std + self.reward_mean,
                               self.config.reward_scale)

    # ---------------------------------------------------------------- subclass interface

    def _encode(self, states: Tensor, reward_tokens: Tensor,
                prev_actions: Tensor | None) -> Tensor:
        """Full pass. states (B,T,S) normalised, reward_tokens (B,T,2) = (rho_t, reset_t),
        prev_actions (B,T,A) = a_{t-1} or None. Returns (B, T-1, 2L): mu and log-variance of
        outputs 1..T-1."""
        raise NotImplementedError

    def _new_cache(self, batch_size: int, kv_dtype: torch.dtype | None) -> BeliefCache:
        raise NotImplementedError

    def _step(self, cache: BeliefCache, state: Tensor, reward_token: Tensor,
              prev_action: Tensor | None, n_max: int, aligned: bool) -> Tensor:
        """One token per row at position cache.lengths (n_max = its maximum; aligned: every
        row is at n_max). Returns (B, 2L); rows at position 0 are replaced by the prior
        afterwards. Does not advance lengths."""
        raise NotImplementedError

    def _clear_rows(self, cache: BeliefCache, mask: Tensor) -> None:
        pass

    # ---------------------------------------------------------------- inputs

    def _check_context_len(self, length: int) -> None:
        if length > self.config.max_context_len:
            raise ValueError(
                f"context of {length} tokens exceeds max_context_len="
                f"{self.config.max_context_len} of this {self.model_type} model; start a new "
                f"context (split it, or `clear` the cache) or build the model with a larger "
                f"max_context_len"
            )

    def _tokens(self, states: Tensor, rewards: Tensor, resets: Tensor,
                actions: Tensor | None) -> tuple[Tensor, Tensor, Tensor | None]:
        """Raw (B,T,...) inputs -> normalised states, reward tokens and previous actions."""
        if states.dim() != 3 or states.shape[-1] != self.config.state_dim:
            raise ValueError(
                f"states must be (B, T, {self.config.state_dim}), got {tuple(states.shape)}"
            )
        B, T, _ = states.shape
        for name, t in (("arrival_rewards", rewards), ("resets", resets)):
            if tuple(t.shape) != (B, T):
                raise ValueError(f"{name} must be (B, T) = {(B, T)}, got {tuple(t.shape)}")
        if T == 0:
            raise ValueError("empty context: T must be >= 1")
        self._check_context_len(T)
        dtype = self.state_mean.dtype
        resets = resets.bool().clone()
        resets[:, 0] = True  # a context always starts with an episode
        rho = self.normalize_rewards(rewards.to(dtype)).masked_fill(resets, 0.0)
        reward_tokens = torch.stack([rho, resets.to(dtype)], dim=-1)  # (B, T, 2)
        prev_actions = None
        if self.uses_actions:
            actions = self._check_actions(actions, (B, T))
            # a_{t-1}, kept across episode boundaries: zeroing it at a reset would tell output
            # t that s_t starts an episode, which no other model learns before output t + 1
            prev_actions = F.pad(actions[:, :-1], (0, 0, 1, 0))
        return self.normalize_states(states.to(dtype)), reward_tokens, prev_actions

    def _check_actions(self, actions: Tensor | None, lead: tuple[int, ...]) -> Tensor:
        shape = (*lead, self.config.action_dim)
        if actions is None:
            raise ValueError(f"{self.model_type} needs actions of shape {shape}")
        if tuple(actions.shape) != shape:
            raise ValueError(f"actions must be {shape}, got {tuple(actions.shape)}")
        return actions.to(self.state_mean.dtype)

    @staticmethod
    def _prior_first(stats: Tensor) -> tuple[Tensor, Tensor]:
        """(B, T-1, 2L) posterior stats of outputs 1..T-1 -> mu, std (B, T, L) with the prior
        N(0, I) at output 0."""
        mu, logvar = F.pad(stats, (0, 0, 1, 0)).chunk(2, dim=-1)
        return mu, torch.exp(0.5 * logvar)

    # ---------------------------------------------------------------- public inference API

    def infer(self, states: Tensor, arrival_rewards: Tensor, resets: Tensor,
              actions: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Beliefs for a batch of whole contexts, one per row.

        states (B,T,S) raw; arrival_rewards (B,T) raw, rho_t (see `arrival_rewards`);
        resets (B,T) bool, frame t starts an episode; actions (B,T,A), a_t taken at s_t
        (varibad only). Returns mu, std (B,T,L): output t is the belief for acting at s_t.
        Rows may be right-padded: causality keeps padding out of earlier outputs.
        """
        s, tokens, prev_a = self._tokens(states, arrival_rewards, resets, actions)
        return self._prior_first(self._encode(s, tokens, prev_a))

    def start(self, batch_size: int, kv_dtype: torch.dtype | None = None) -> BeliefCache:
        """A fresh cache of `batch_size` empty contexts, on the model's device.

        `kv_dtype` stores an attention model's cached keys and values, and computes its step
        attention, in that dtype (default: the model's). torch.bfloat16 halves what a step
        reads, the cost of long contexts (bench/belief_step.py), at bf16 precision. Recurrent
        models cache no keys or values and keep their state in the model's dtype.
        """
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        return self._new_cache(batch_size, kv_dtype)

    @torch.no_grad()
    def time_step(self, batch_size: int, position: int, kv_dtype: torch.dtype | None = None,
                  repeats: int = 5) -> float:
        """Seconds of one `step` of `batch_size` rows at `position` of their contexts (the
        median of `repeats`, after one untimed), on the model's device and the caller's
        threads: what a step costs there, e.g. to choose a `kv_dtype` (`caches_keys_values`).

        The cache is a fresh one whose rows are set at `position` with zeros in every slot:
        the step does a real step's work on numbers that mean nothing.

            seconds = belief.time_step(4, 2_500, torch.bfloat16)
        """
        if not 0 <= position < self.config.max_context_len:
            raise ValueError(f"position must be in 0..{self.config.max_context_len - 1} "
                             f"(max_context_len), got {position}")
        if repeats <= 0:
            raise ValueError(f"repeats must be positive, got {repeats}")
        cache = self.start(batch_size, kv_dtype)
        weight = self.state_mean
        state = weight.new_zeros(batch_size, self.config.state_dim)
        reward = weight.new_zeros(batch_size)
        reset = torch.zeros(batch_size, dtype=torch.bool, device=weight.device)
        action = weight.new_zeros(batch_size, self.config.action_dim) if self.uses_actions \
            else None
        seconds = []
        for _ in range(repeats + 1):
            cache.lengths.fill_(position)  # a step advances it
            if weight.is_cuda:
                torch.cuda.synchronize(weight.device)
            tick = time.perf_counter()
            self.step(cache, state, reward, reset, action)
            if weight.is_cuda:
                torch.cuda.synchronize(weight.device)
            seconds.append(time.perf_counter() - tick)
        return statistics.median(seconds[1:])

    @torch.no_grad()
    def step(self, cache: BeliefCache, state: Tensor, arrival_reward: Tensor, reset: Tensor,
             action: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Add one frame per row and return its belief (inference only, no gradients).

        state (B,S) raw s_t; arrival_reward (B,) raw rho_t (reward received on arriving at
        s_t, ignored where reset); reset (B,) bool, s_t starts an episode; action (B,A) the
        previous action a_{t-1} of this context (varibad only): at an episode's first frame the
        last action of the previous episode, as `infer` reads it; ignored at a context's first
        frame. Returns mu, std (B,L), the numbers `infer` gives at this position (the prior at
        a context's first frame). Costs O(context) per row.
        """
        self._check_step(cache, state, arrival_reward, reset)
        B = cache.batch_size
        # one host sync per step, shared by all layers
        n_min, n_max = torch.stack(torch.aminmax(cache.lengths)).tolist()
        self._check_context_len(n_max + 1)
        dtype = self.state_mean.dtype
        # rows at a context's first token (none when n_min > 0: the ops are skipped)
        first = cache.lengths == 0 if n_min == 0 else None  # (B,)
        reset = reset.bool() if first is None else reset.bool() | first
        rho = self.normalize_rewards(arrival_reward.to(dtype)).masked_fill(reset, 0.0)
        reward_token = torch.stack([rho, reset.to(dtype)], dim=-1)  # (B, 2)
        prev_action = None
        if self.uses_actions:
            prev_action = self._check_actions(action, (B,))
            if first is not None:
                prev_action = prev_action.masked_fill(first[:, None], 0.0)
        stats = self._step(cache, self.normalize_states(state.to(dtype)), reward_token, prev_action,
                           n_max, n_min == n_max)
        if first is not None:
            stats = stats.masked_fill(first[:, None], 0.0)  # prior: mu 0, log-variance 0
        cache.lengths += 1
        mu, logvar = stats.chunk(2, dim=-1)
        return mu, torch.exp(0.5 * logvar)

    def _check_step(self, cache: BeliefCache, state: Tensor, arrival_reward: Tensor,
                    reset: Tensor) -> None:
        B = cache.batch_size
        if state.dim() != 2 or tuple(state.shape) != (B, self.config.state_dim):
            raise ValueError(
                f"state must be (B, S) = {(B, self.config.state_dim)}, got {tuple(state.shape)}"
            )
        for name, t in (("arrival_reward", arrival_reward), ("reset", reset)):
            if tuple(t.shape) != (B,):
                raise ValueError(f"{name} must be (B,) = ({B},), got {tuple(t.shape)}")

    def clear(self, cache: BeliefCache, mask: Tensor) -> None:
        """Start a new context (a new meta-episode) in the rows where mask (B,) is True."""
        mask = torch.as_tensor(mask, device=cache.lengths.device).bool()
        if tuple(mask.shape) != (cache.batch_size,):
            raise ValueError(f"mask must be ({cache.batch_size},), got {tuple(mask.shape)}")
        cache.lengths.masked_fill_(mask, 0)
        self._clear_rows(cache, mask)

    # ---------------------------------------------------------------- ELBO

    def _read_batch(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor | None]:
        unknown = sorted(set(batch) - set(ELBO_KEYS))
        if unknown:
            raise ValueError(f"unknown elbo batch keys {unknown}; allowed: {list(ELBO_KEYS)}")
        for key in ("states", "next_rewards", "resets"):
            if key not in batch:
                raise ValueError(f"elbo batch needs {key!r}")
        states = batch["states"]
        if states.dim() != 3:
            raise ValueError(f"states must be (B, T, S), got {tuple(states.shape)}")
        B, T, _ = states.shape
        if T < 2:
            raise ValueError("elbo needs contexts of at least 2 frames (one transition)")
        device = states.device
        out: dict[str, Tensor | None] = {k: batch.get(k) for k in ELBO_KEYS}
        for key in ("next_rewards", "resets", "valid", "target_mask", "arrival_rewards"):
            if out[key] is not None and tuple(out[key].shape) != (B, T):
                raise ValueError(f"{key} must be (B, T) = {(B, T)}, got {tuple(out[key].shape)}")
        resets = out["resets"].bool()
        valid = out["valid"]
        valid = torch.ones(B, T, dtype=torch.bool, device=device) if valid is None else valid.bool()
        if (valid[:, 1:] & ~valid[:, :-1]).any():
            raise ValueError("valid must be a prefix of each row (right padding only)")
        target_mask = out["target_mask"]
        if target_mask is None:
            # the last frame of the window has no known successor
            target_mask = F.pad(~resets[:, 1:], (0, 1), value=False)
        out.update(resets=resets, valid=valid, target_mask=target_mask.bool())
        if out["arrival_rewards"] is None:
            out["arrival_rewards"] = arrival_rewards(out["next_rewards"], resets)
        if self.needs_actions:
            out["actions"] = self._check_actions(out["actions"], (B, T))
        if self.goal_decoder is not None:
            goals = out["goals"]
            if goals is None:
                raise ValueError("elbo batch needs 'goals' (B, T, goal_dim): this model decodes "
                                 "the goal (beta_goal > 0)")
            if tuple(goals.shape) != (B, T, self.config.goal_dim):
                raise ValueError(f"goals must be (B, T, goal_dim) = "
                                 f"{(B, T, self.config.goal_dim)}, got {tuple(goals.shape)}")
        return out

    def elbo(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Negative ELBO of a batch of contexts (one per row), to minimise.

        batch keys (raw values, B rows, T frames):
          states        (B,T,S) float  s_t
          next_rewards  (B,T)   float  `next.reward` of frame t, i.e. r_{t+1}
          resets        (B,T)   bool   frame t is the first of an episode
          valid         (B,T)   bool   optional, frame is real (a prefix of the row; default all)
          target_mask   (B,T)   bool   optional, frame t is not the last of its episode, so
                                       (t -> t+1) is a transition (default: resets[t+1])
          actions       (B,T,A) float  a_t; needed by varibad and by a state decoder
          arrival_rewards (B,T) float  optional override of arrival_rewards(next_rewards, resets)
          goals         (B,T,G) float  the context's hidden goal (privileged); needed where
                                       beta_goal > 0, NaN where unknown; ignored otherwise
        Unknown keys raise. Output t >= 1 (a valid frame) is sampled b_t ~ N(mu, std) and
        decodes transition t-1 -> t where valid[t-1], valid[t], target_mask[t-1] and not
        resets[t]; with decode="all" also `decode_samples` random such transitions of its row.

        Returns loss = beta_reward * reward_mse + beta_state * state_mse + beta_kl * kl, with
        MSEs on normalised targets (raw rewards with ``reward_targets="raw"``; state MSE
        averaged over dimensions) and kl = KL(q_t || N(0,I)) (``kl_to="previous"``:
        KL(q_t || q_{t-1})) summed over latent dims, all averaged over their valid terms;
        with beta_goal > 0 also + beta_goal * goal_mse, the normalised goal decoded from every
        output's sampled belief (averaged over outputs and goal dimensions).
        """
        cfg = self.config
        b = self._read_batch(batch)
        states = b["states"]
        s, tokens, prev_a = self._tokens(states, b["arrival_rewards"], b["resets"], b["actions"])
        mu, logvar = self._encode(s, tokens, prev_a).chunk(2, dim=-1)  # (B, T-1, L): outputs 1..
        std = torch.exp(0.5 * logvar)
        belief = mu + std * torch.randn_like(std)

        valid, resets = b["valid"], b["resets"]
        belief_ok = valid[:, 1:]  # (B, T-1)
        transition_ok = (valid[:, :-1] & valid[:, 1:] & b["target_mask"][:, :-1]
                         & ~resets[:, 1:])  # (B, T-1): transition j = t-1 -> t
        reward_target = self.reward_target(b["next_rewards"].to(s.dtype))[:, :-1]  # r_{j+1}
        actions = b["actions"]
        # transition j: state s_j, successor s_{j+1}, action a_j, reward r_{j+1}
        parts = [s[:, :-1], s[:, 1:], reward_target.unsqueeze(-1)]
        if actions is not None:
            parts.append(actions[:, :-1])
        transitions = torch.cat(parts, dim=-1)  # (B, T-1, 2S + 1 [+ A])
        beliefs, weights = belief, transition_ok.to(s.dtype)
        if cfg.decode == "all":
            # own transition plus K random transitions of the same row, past and future
            K = cfg.decode_samples
            B, n, _ = transitions.shape
            pick = transition_ok.to(s.dtype)
            pick = pick + (pick.sum(1, keepdim=True) == 0).to(s.dtype)  # rows without any
            idx = torch.multinomial(pick, n * K, replacement=True).view(B, n * K)  # (B, n*K)
            sampled = transitions.gather(1, idx.unsqueeze(-1).expand(-1, -1,
                                                                     transitions.shape[-1]))
            sampled = sampled.view(B, n, K, -1)
            sampled_ok = (transition_ok.gather(1, idx).view(B, n, K)
                          & belief_ok.unsqueeze(-1))
            transitions = torch.cat([transitions.unsqueeze(2), sampled], dim=2)  # (B,n,K+1,D)
            beliefs = belief.unsqueeze(2).expand(-1, -1, K + 1, -1)
            weights = torch.cat([transition_ok.unsqueeze(2), sampled_ok], dim=2).to(s.dtype)
        S = cfg.state_dim
        state, next_state = transitions[..., :S], transitions[..., S:2 * S]
        target = transitions[..., 2 * S]
        action = transitions[..., 2 * S + 1:] if actions is not None else None
        denom = weights.sum().clamp(min=1.0)
        pred = self.reward_decoder(beliefs, state, next_state, action)
        reward_mse = (((pred - target) ** 2) * weights).sum() / denom
        out = {"reward_mse": reward_mse}
        loss = cfg.beta_reward * reward_mse
        if self.state_decoder is not None:
            pred_state = self.state_decoder(beliefs, state, action)
            state_err = ((pred_state - next_state) ** 2).mean(-1)
            out["state_mse"] = (state_err * weights).sum() / denom
            loss = loss + cfg.beta_state * out["state_mse"]
        if cfg.kl_to == "previous":  # output t against output t - 1, output 1 against N(0, I)
            kl = gaussian_kl(mu, logvar, F.pad(mu[:, :-1], (0, 0, 1, 0)),
                             F.pad(logvar[:, :-1], (0, 0, 1, 0)))  # (B, T-1)
        else:
            kl = 0.5 * (mu.pow(2) + std.pow(2) - 1.0 - logvar).sum(-1)  # (B, T-1)
        out["kl"] = (kl * belief_ok).sum() / belief_ok.sum().clamp(min=1)
        loss = loss + cfg.beta_kl * out["kl"]
        if self.goal_decoder is not None:
            goal = (b["goals"][:, 1:].to(s.dtype) - self.goal_mean) / self.goal_std  # (B,T-1,G)
            known = belief_ok & torch.isfinite(goal).all(-1)  # (B, T-1)
            goal_err = ((self.goal_decoder(belief) - goal.nan_to_num()) ** 2).mean(-1)
            out["goal_mse"] = (goal_err * known).sum() / known.sum().clamp(min=1)
            loss = loss + cfg.beta_goal * out["goal_mse"]
        out["loss"] = loss
        return out
