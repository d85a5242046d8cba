"""The PPO agent's networks (the paper's Table: PPO rows)."""

from __future__ import annotations

from dataclasses import dataclass

from craft_model.configuration_belief import require_layers, require_positive

BELIEF_INPUTS = ("belief", "goal")


@dataclass
class PolicyConfig:
    state_dim: int
    action_dim: int
    belief_dim: int = 0  # latent size of the belief (its mean and std both enter); 0: none
    hidden_layers: tuple[int, ...] = (256, 256)  # tanh, actor and critic alike
    state_embed_dim: int = 64
    belief_embed_dim: int = 64
    init_log_std: float = 0.0
    # "belief": the belief's (mu, sigma), 2 x belief_dim wide; "goal": the hidden goal itself
    # (belief_dim wide) in its place, an oracle: an upper bound for research, never a result
    belief_input: str = "belief"
    # "goal" only: the std (in the goal's units, metres) of Gaussian noise on the goal the
    # policy reads, drawn once per meta-episode: an oracle that knows the goal only so well,
    # which says how precise a belief must be to be worth something (0: the exact goal)
    goal_noise: float = 0.0
    normalize_belief: bool = False  # the belief input through a running normaliser, as the state
    # the belief input as an exponential moving average of (mu, sigma) over a meta-episode's
    # steps, b_t = a b_{t-1} + (1 - a) (mu_t, sigma_t), restarted with each meta-episode: a
    # belief whose mean jitters from step to step reaches the policy steadier, about 1 / (1 - a)
    # steps late (0: the belief as it is; whoever steps the belief applies it: smoothed_belief)
    belief_smoothing: float = 0.0
    std_range: tuple[float, float] | None = None  # the action std clamped to [low, high]

    def __post_init__(self) -> None:
        self.hidden_layers = tuple(self.hidden_layers)
        require_positive("state_dim", self.state_dim)
        require_positive("action_dim", self.action_dim)
        if isinstance(self.belief_dim, bool) or self.belief_dim < 0:
            raise ValueError(f"belief_dim must be >= 0, got {self.belief_dim!r}")
        require_layers("hidden_layers", self.hidden_layers)
        require_positive("state_embed_dim", self.state_embed_dim)
        require_positive("belief_embed_dim", self.belief_embed_dim)
        if self.belief_input not in BELIEF_INPUTS:
            raise ValueError(f"belief_input must be one of {BELIEF_INPUTS}, got "
                             f"{self.belief_input!r}")
        if not self.goal_noise >= 0:
            raise ValueError(f"goal_noise must be >= 0, got {self.goal_noise!r}")
        if self.goal_noise and self.belief_input != "goal":
            raise ValueError("goal_noise is the noise on an oracle's goal: it needs "
                             f"belief_input 'goal', got {self.belief_input!r}")
        if not 0 <= self.belief_smoothing < 1:
            raise ValueError(f"belief_smoothing must be in [0, 1), got {self.belief_smoothing!r}")
        if self.belief_smoothing and (self.belief_input != "belief" or not self.belief_dim):
            raise ValueError("belief_smoothing averages a belief's (mu, sigma) over the steps: "
                             "it needs a belief input (an oracle's goal is constant over a "
                             "meta-episode)")
        if self.std_range is not None:
            self.std_range = tuple(self.std_range)
            low, high = self.std_range
            if not 0 < low <= high:
                raise ValueError(f"std_range must be (low, high) with 0 < low <= high, got "
                                 f"{self.std_range}")

    @property
    def input_dim(self) -> int:
        """The width of the belief input: (mu, sigma), or the goal; 0 without one."""
        return self.belief_dim * (2 if self.belief_input == "belief" else 1)
