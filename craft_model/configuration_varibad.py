"""Configuration of the VariBAD baseline ("varibad")."""

from __future__ import annotations

from dataclasses import dataclass

from craft_model.configuration_belief import require_positive
from craft_model.configuration_gru import GRUConfig


@dataclass
class VariBADConfig(GRUConfig):
    """VariBAD's encoder (embed state, previous action, reward; then a GRU) and decoders.

    Defaults follow the VariBAD configuration for ML-10 in SDVT (`config/ml10/
    args_ml10_VariBAD.py`, the implementation the paper compares against): embeddings 32 (state),
    16 (action), 16 (reward), GRU 256, reward and state decoders [64, 64, 32], state decoding on,
    KL to the previous posterior (`kl_to_gauss_prior=False`) and decoding of rewards and states
    of past and future transitions of the context (`decode_only_past=False`; here
    `decode_samples` of them per belief, VariBAD's `vae_subsample_decodes`). The state
    embedding size is also used by the decoders, as in VariBAD.
    """

    action_embed_dim: int = 16
    decode_state: bool = True
    decode: str = "all"
    kl_to: str = "previous"
    reward_decoder_next_state: bool = True  # VariBAD's reward decoder always reads s_{j+1}

    def __post_init__(self) -> None:
        if self.action_dim == 0:
            raise ValueError("varibad conditions on actions: action_dim must be > 0")
        if not self.reward_decoder_next_state:
            raise ValueError("varibad's reward decoder always reads the next state: "
                             "reward_decoder_next_state must be True")
        super().__post_init__()
        require_positive("action_embed_dim", self.action_embed_dim)
