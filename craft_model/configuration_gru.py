"""Configuration of the action-free GRU baseline ("gru")."""

from __future__ import annotations

from dataclasses import dataclass

from craft_model.configuration_belief import BeliefConfig, require_positive


@dataclass
class GRUConfig(BeliefConfig):
    """A GRU over (state, arrival reward, reset flag) tokens, with CRAFT's heads and decoders.

    Embedding sizes match CRAFT's; the hidden size matches the VariBAD baseline used for ML-10
    (SDVT's `args_ml10_VariBAD.py`: `encoder_gru_hidden_size=256`).
    """

    state_embed_dim: int = 32
    reward_embed_dim: int = 16
    hidden_size: int = 256

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("state_embed_dim", "reward_embed_dim", "hidden_size"):
            require_positive(name, getattr(self, name))
