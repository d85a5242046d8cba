"""Belief models for context-adaptive meta-RL: CRAFT and its recurrent baselines.

Pure torch; the data pipeline passes shapes and normalisation statistics in.

    belief = build_belief("craft", state_dim=39, action_dim=4, state_mean=..., state_std=...)
    losses = belief.elbo(batch)                       # training
    mu, std = belief.infer(states, arrival_rewards(next_rewards, resets), resets)
    cache = belief.start(n_envs)                      # rollouts
    mu, std = belief.step(cache, state, arrival_reward, reset)
    belief.clear(cache, new_meta_episode)
    save_belief(belief, "run/checkpoints/last"); belief = load_belief("run")
"""

from craft_model.checkpoint import (
    MODEL_TYPES,
    build_belief,
    load_belief,
    needs_actions,
    save_belief,
)
from craft_model.configuration_belief import BeliefConfig
from craft_model.configuration_craft import CraftConfig
from craft_model.configuration_gru import GRUConfig
from craft_model.configuration_varibad import VariBADConfig
from craft_model.modeling_belief import (
    BeliefCache,
    BeliefModel,
    arrival_rewards,
    scale_rewards,
    unscale_rewards,
)
from craft_model.modeling_craft import CraftBelief
from craft_model.modeling_gru import GRUBelief
from craft_model.modeling_varibad import VariBADBelief

__all__ = [
    "MODEL_TYPES",
    "BeliefCache",
    "BeliefConfig",
    "BeliefModel",
    "CraftBelief",
    "CraftConfig",
    "GRUBelief",
    "GRUConfig",
    "VariBADBelief",
    "VariBADConfig",
    "arrival_rewards",
    "build_belief",
    "load_belief",
    "needs_actions",
    "save_belief",
    "scale_rewards",
    "unscale_rewards",
]
