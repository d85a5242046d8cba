"""Recurrent baselines: the action-free GRU ("gru"), and the base VariBAD extends.

Alignment (the same information as CRAFT at every output, see `modeling_belief`): the GRU
reads token x_t = (s_t, rho_{t-1}, reset_{t-1}) -- the state paired with the *previous*
frame's arrival reward -- so that its hidden state after x_t has seen s_0..s_t and
rho_0..rho_{t-1}, exactly what CRAFT's h_{t-1} sees. x_0 carries a zero reward token. Output t
is psi(hidden after x_t); output 0 is replaced by the prior, as for CRAFT.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from craft_model.configuration_gru import GRUConfig
from craft_model.modeling_belief import BeliefCache, BeliefModel


def feature(in_dim: int, out_dim: int) -> nn.Sequential:
    """VariBAD's FeatureExtractor: one linear layer and a ReLU."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.ReLU())


@dataclass
class GRUCache(BeliefCache):
    """hidden (1, B, H) after each row's last token, and that token's reward token (B, 2),
    which the next GRU input pairs with the next state. Cleared rows restart from zeros."""

    hidden: Tensor
    last_reward_token: Tensor


class GRUBelief(BeliefModel):
    """Action-free GRU over (state, arrival reward, reset) tokens, with CRAFT's heads,
    decoders and ELBO."""

    config_class = GRUConfig

    def __init__(self, config: GRUConfig):
        super().__init__(config)
        self.state_embed = feature(config.state_dim, config.state_embed_dim)
        self.reward_embed = feature(2, config.reward_embed_dim)
        self.drop = nn.Dropout(config.dropout)
        self.gru = nn.GRU(self._token_dim(), config.hidden_size, batch_first=True)
        # VariBAD's initialisation of the recurrent cell
        for name, param in self.gru.named_parameters():
            if "bias" in name:
                nn.init.zeros_(param)
            else:
                nn.init.orthogonal_(param)
        self.head = nn.Linear(config.hidden_size, 2 * config.latent_dim)  # mu, log-variance

    @property
    def model_type(self) -> str:
        return "gru"

    def _token_dim(self) -> int:
        return self.config.state_embed_dim + self.config.reward_embed_dim

    def _embed(self, states: Tensor, prev_reward_tokens: Tensor,
               prev_actions: Tensor | None) -> Tensor:
        return torch.cat([self.state_embed(states), self.reward_embed(prev_reward_tokens)], -1)

    def _encode(self, states: Tensor, reward_tokens: Tensor,
                prev_actions: Tensor | None) -> Tensor:
        if self.reward_lag:
            reward_tokens = F.pad(reward_tokens[:, :-1], (0, 0, 1, 0))  # (B, T, 2): rho_{t-1}
        out, _ = self.gru(self.drop(self._embed(states, reward_tokens, prev_actions)))
        return self.head(out[:, 1:])  # (B, T-1, 2L)

    def _new_cache(self, batch_size: int, kv_dtype: torch.dtype | None) -> GRUCache:
        weight = self.head.weight
        return GRUCache(
            lengths=torch.zeros(batch_size, dtype=torch.long, device=weight.device),
            hidden=weight.new_zeros(1, batch_size, self.config.hidden_size),
            last_reward_token=weight.new_zeros(batch_size, 2),
        )

    def _step(self, cache: GRUCache, state: Tensor, reward_token: Tensor,
              prev_action: Tensor | None, n_max: int, aligned: bool) -> Tensor:
        paired = cache.last_reward_token if self.reward_lag else reward_token
        x = self.drop(self._embed(state, paired, prev_action))[:, None]
        out, cache.hidden = self.gru(x, cache.hidden)  # (B, 1, H)
        cache.last_reward_token = reward_token.to(cache.last_reward_token.dtype)
        return self.head(out[:, 0])

    def _clear_rows(self, cache: GRUCache, mask: Tensor) -> None:
        cache.hidden[:, mask] = 0.0
        cache.last_reward_token[mask] = 0.0
