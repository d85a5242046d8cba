"""VariBAD baseline (Zintgraf et al.): GRU over embedded (previous action, state, reward).

As in VariBAD's `RNNEncoder`, each input has its own linear+ReLU embedding and the GRU reads
their concatenation; its reward decoder sees (b, s_{j+1}, a_j, s_j) and its state decoder
(b, s_j, a_j), each with its own embeddings. Its token is VariBAD's own, x_t = (a_{t-1}, s_t,
r_t, reset_t): output t has seen s_0..s_t, a_0..a_{t-1} and rho_0..rho_t, one reward more than
CRAFT's and the GRU's output t (``reward_lag = 0``), as in the original, where the belief at
s_t includes the reward of arriving there. The reset flag is ours (VariBAD's BAMDP tokens do
not mark episode starts; here a reset's reward token is 0, so the flag says it is no reward).
At an episode's first frame a_{t-1} is the previous episode's last action (zero at a context's
first frame), as the meta-episode continues. The defaults are SDVT's ML-10 VariBAD objective:
KL to the previous posterior (``kl_to_gauss_prior=False``) and decoding of past and future
rewards (``decode_only_past=False``), see ``VariBADConfig``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from craft_model.configuration_varibad import VariBADConfig
from craft_model.modeling_belief import mlp
from craft_model.modeling_gru import GRUBelief, feature


class VariBADRewardDecoder(nn.Module):
    def __init__(self, config: VariBADConfig):
        super().__init__()
        es, ea = config.state_embed_dim, config.action_embed_dim
        self.state_embed = feature(config.state_dim, es)
        self.action_embed = feature(config.action_dim, ea)
        self.net = mlp(config.latent_dim + 2 * es + ea, config.reward_decoder_layers, 1)

    def forward(self, belief: Tensor, state: Tensor, next_state: Tensor,
                action: Tensor | None) -> Tensor:
        h = torch.cat([belief, self.state_embed(next_state), self.action_embed(action),
                       self.state_embed(state)], dim=-1)
        return self.net(h).squeeze(-1)


class VariBADStateDecoder(nn.Module):
    def __init__(self, config: VariBADConfig):
        super().__init__()
        es, ea = config.state_embed_dim, config.action_embed_dim
        self.state_embed = feature(config.state_dim, es)
        self.action_embed = feature(config.action_dim, ea)
        self.net = mlp(config.latent_dim + es + ea, config.state_decoder_layers,
                       config.state_dim)

    def forward(self, belief: Tensor, state: Tensor, action: Tensor) -> Tensor:
        h = torch.cat([belief, self.state_embed(state), self.action_embed(action)], dim=-1)
        return self.net(h)


class VariBADBelief(GRUBelief):
    """VariBAD's encoder and decoders behind the common belief interface."""

    config_class = VariBADConfig
    uses_actions = True
    reward_lag = 0
    reward_decoder_class = VariBADRewardDecoder
    state_decoder_class = VariBADStateDecoder

    def __init__(self, config: VariBADConfig):
        super().__init__(config)
        self.action_embed = feature(config.action_dim, config.action_embed_dim)

    @property
    def model_type(self) -> str:
        return "varibad"

    def _token_dim(self) -> int:
        return super()._token_dim() + self.config.action_embed_dim

    def _embed(self, states: Tensor, prev_reward_tokens: Tensor,
               prev_actions: Tensor | None) -> Tensor:
        return torch.cat([self.action_embed(prev_actions), self.state_embed(states),
                          self.reward_embed(prev_reward_tokens)], dim=-1)
