"""A pretrained belief in any RL library: the belief's (mu, sigma) appended to the observation.

:class:`BeliefObservation` wraps a Gymnasium environment whose observation is the state the
belief reads (MetaWorld's 39-d, goal hidden), best a :class:`craft_data.gym_wrappers.
MetaEpisode`, so that one Gymnasium episode is one meta-episode. It steps the belief
incrementally (``BeliefModel.step``, one frame per observation, O(context)) with the alignment
of ``craft finetune``: each observation with the reward of arriving in it and whether it starts
an inner episode (``info["episode_start"]``), and the context is cleared at every ``reset``, a
new meta-episode. The belief is inference only and frozen: no gradient of the agent's
library ever reaches it.

    env = BeliefObservation(metaworld_meta_env("reach-v3"), "runs/pre-craft")
    env = BeliefObservation(metaworld_meta_env("reach-v3"), "runs/pre-craft", smoothing=0.8)

With ``smoothing`` A the belief part is the moving average b_t = A b_{t-1} + (1 - A)
(mu_t, sigma_t) over the meta-episode, what ``craft finetune --ppo belief_smoothing=A`` feeds
its policy.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from craft_model import BeliefModel, load_belief
from craft_model.modeling_policy import smoothed_belief


class BeliefObservation(gym.ObservationWrapper):
    """Observation ``s_t`` -> ``[s_t, mu_t, sigma_t]`` (float32), the belief for acting at s_t.

    ``belief``: a :class:`BeliefModel` or what ``load_belief`` takes (a run directory, a
    checkpoint directory, a hub model id). ``kv_dtype``: the dtype of the cached keys and
    values (default the model's; ``torch.bfloat16`` is faster on long contexts, its beliefs
    within about 2e-2 of float32's on a trained model). The belief at the final observation
    of a meta-episode (the truncation, which a library bootstraps from) has seen the whole
    meta-episode. ``smoothing`` in [0, 1): the belief part as its moving average over the
    meta-episode, restarted at every ``reset`` (0: the belief as it is).
    """

    def __init__(self, env: gym.Env, belief: BeliefModel | str | os.PathLike,
                 device: str | torch.device = "cpu", kv_dtype: torch.dtype | None = None,
                 smoothing: float = 0.0) -> None:
        super().__init__(env)
        if not 0 <= smoothing < 1:
            raise ValueError(f"smoothing must be in [0, 1), got {smoothing!r}")
        self.smoothing = smoothing
        self._smoothed: np.ndarray | None = None
        self.device = torch.device(device)
        self.belief = (belief if isinstance(belief, BeliefModel)
                       else load_belief(belief, device=self.device)).to(self.device).eval()
        self.kv_dtype = kv_dtype
        space = env.observation_space
        state_dim = self.belief.config.state_dim
        if not isinstance(space, gym.spaces.Box) or space.shape != (state_dim,):
            raise ValueError(f"the belief reads {state_dim}-d states; the environment's "
                             f"observation space is {space}")
        latent = self.belief.config.latent_dim
        self.observation_space = gym.spaces.Box(
            low=np.concatenate([space.low, np.full(latent, -np.inf), np.zeros(latent)]).astype(
                np.float32),
            high=np.concatenate([space.high, np.full(2 * latent, np.inf)]).astype(np.float32),
            dtype=np.float32)
        self._cache = None
        self._arrival, self._reset = 0.0, True
        self._action = torch.zeros(1, self.belief.config.action_dim or 1, device=self.device)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        # a new meta-episode: a new task, so a cleared context
        self._cache = self.belief.start(1, kv_dtype=self.kv_dtype)
        self._smoothed = None
        self._arrival, self._reset = 0.0, True
        self._action.zero_()
        obs, info = self.env.reset(seed=seed, options=options)
        return self.observation(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._arrival = float(reward)
        self._reset = bool(info.get("episode_start", False))
        if self.belief.uses_actions:  # the action as executed: clipped to the action space
            space = self.env.action_space
            executed = np.clip(action, space.low, space.high) if isinstance(
                space, gym.spaces.Box) else action
            self._action = torch.as_tensor(np.asarray(executed, np.float32).reshape(1, -1),
                                           device=self.device)
        return self.observation(obs), reward, terminated, truncated, info

    def observation(self, observation: np.ndarray) -> np.ndarray:
        if self._cache is None:
            raise RuntimeError("call reset() before step()")
        state = torch.as_tensor(np.asarray(observation, np.float32).reshape(1, -1),
                                device=self.device)
        mu, std = self.belief.step(
            self._cache, state, torch.tensor([self._arrival], device=self.device),
            torch.tensor([self._reset], device=self.device),
            self._action if self.belief.uses_actions else None)
        b = torch.cat([mu[0], std[0]]).float().cpu().numpy()
        if self.smoothing:
            b = self._smoothed = smoothed_belief(self._smoothed, b, self.smoothing)
        return np.concatenate([np.asarray(observation, np.float32).reshape(-1), b])
