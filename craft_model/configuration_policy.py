"""The PPO agent's networks (the paper's Table: PPO rows)."""

from __future__ import annotations

from dataclasses import dataclass

from craft_model.configuration_belief import require_layers, require_positive


@dataclass
class PolicyConfig:
    state_dim: int
    action_dim: int
    belief_dim: int = 0  # latent size of the belief (its mean and std both enter); 0: none
    hidden_layers: tuple[int, ...] = (256, 256)  # tanh, actor and critic alike
    state_embed_dim: int = 64
    belief_embed_dim: int = 64
    init_log_std: float = 0.0

    def __post_init__(self) -> None:
        self.hidden_layers = tuple(self.hidden_layers)
        require_positive("state_dim", self.state_dim)
        require_positive("action_dim", self.action_dim)
        if isinstance(self.belief_dim, bool) or self.belief_dim < 0:
            raise ValueError(f"belief_dim must be >= 0, got {self.belief_dim!r}")
        require_layers("hidden_layers", self.hidden_layers)
        require_positive("state_embed_dim", self.state_embed_dim)
        require_positive("belief_embed_dim", self.belief_embed_dim)
