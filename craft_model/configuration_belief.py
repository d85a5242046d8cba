"""Fields shared by every belief model: data sizes, latent, decoders and the ELBO."""

from __future__ import annotations

from dataclasses import dataclass

DECODE_MODES = ("next", "all")
KL_TARGETS = ("prior", "previous")
REWARD_TARGETS = ("normalized", "raw")
REWARD_SCALES = ("linear", "symlog")


def require_positive(name: str, value: int | float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or value <= 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")


def require_layers(name: str, layers: tuple[int, ...]) -> None:
    if not all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in layers):
        raise ValueError(f"{name} must be a sequence of positive layer widths, got {layers!r}")


@dataclass
class BeliefConfig:
    """Base configuration; each model adds its own sequence-model fields.

    Defaults are the paper's (Table "Action-Free Transformer Belief Model and RL
    Hyperparameters"). `state_dim` and `action_dim` come from the data, never guessed.
    """

    state_dim: int
    action_dim: int = 0  # 0 is allowed for action-free models without a state decoder
    latent_dim: int = 5
    reward_decoder_layers: tuple[int, ...] = (64, 64, 32)
    state_decoder_layers: tuple[int, ...] = (64, 64, 32)
    decode_state: bool = False  # add f_s(s_i, a_i, b_i) -> s_{i+1} to the ELBO (needs actions)
    # "next": belief b_i decodes only r_{i+1} (the paper); "all": it also decodes the rewards
    # (and states) of `decode_samples` random transitions of its context, past and future,
    # as VariBAD does.
    decode: str = "next"
    decode_samples: int = 16
    # f_r reads (s_j, b) (the paper) or, with True, (s_j, s_{j+1}, b): MetaWorld's reward is a
    # function of the state reached, so a belief that holds the goal decodes it exactly
    reward_decoder_next_state: bool = False
    # "prior": KL(q_t || N(0, I)) at every output (the paper); "previous": KL(q_t || q_{t-1}),
    # N(0, I) for the first output (VariBAD's kl_to_gauss_prior=False)
    kl_to: str = "prior"
    # "normalized": decode (r - mean) / std (the paper's ELBO as we read it); "raw": decode r,
    # which weighs the reward term std^2 times more against the KL
    reward_targets: str = "normalized"
    # "linear": the model reads (and decodes) r, normalised (the paper); "symlog": it reads and
    # decodes sign(r) log(1 + |r|), normalised by that's statistics (DreamerV3's symlog), so
    # that collections whose rewards sit far apart (a wandering arm's about 1.4, a scripted
    # arm's near the goal about 10) both reach the model with their differences legible; with
    # reward_targets="raw" it still decodes r itself
    reward_scale: str = "linear"
    beta_reward: float = 10.0
    beta_state: float = 200.0
    beta_kl: float = 0.1
    # privileged task supervision (Humplik et al. 2019, "Meta reinforcement learning as task
    # inference"): with beta_goal > 0 every output also decodes the hidden goal of its context,
    # normalised, from its belief through `goal_decoder_layers` (empty: linear). Training data
    # must carry the goal (goal_dim of it); nothing at inference reads it. 0: the paper's ELBO.
    beta_goal: float = 0.0
    goal_dim: int = 0
    goal_decoder_layers: tuple[int, ...] = ()
    max_context_len: int = 10_000
    dropout: float = 0.0

    def __post_init__(self) -> None:
        # JSON gives lists; keep tuples so configs compare and hash the same after a round trip.
        self.reward_decoder_layers = tuple(self.reward_decoder_layers)
        self.state_decoder_layers = tuple(self.state_decoder_layers)
        self.goal_decoder_layers = tuple(self.goal_decoder_layers)
        require_positive("state_dim", self.state_dim)
        if isinstance(self.action_dim, bool) or not isinstance(self.action_dim, int):
            raise ValueError(f"action_dim must be an int >= 0, got {self.action_dim!r}")
        if self.action_dim < 0:
            raise ValueError(f"action_dim must be >= 0, got {self.action_dim}")
        if self.decode_state and self.action_dim == 0:
            raise ValueError("decode_state=True needs actions: action_dim must be > 0")
        require_positive("latent_dim", self.latent_dim)
        require_layers("reward_decoder_layers", self.reward_decoder_layers)
        require_layers("state_decoder_layers", self.state_decoder_layers)
        if self.decode not in DECODE_MODES:
            raise ValueError(f"decode must be one of {DECODE_MODES}, got {self.decode!r}")
        require_positive("decode_samples", self.decode_samples)
        if self.kl_to not in KL_TARGETS:
            raise ValueError(f"kl_to must be one of {KL_TARGETS}, got {self.kl_to!r}")
        if self.reward_targets not in REWARD_TARGETS:
            raise ValueError(f"reward_targets must be one of {REWARD_TARGETS}, got "
                             f"{self.reward_targets!r}")
        if self.reward_scale not in REWARD_SCALES:
            raise ValueError(f"reward_scale must be one of {REWARD_SCALES}, got "
                             f"{self.reward_scale!r}")
        for name in ("beta_reward", "beta_state", "beta_kl", "beta_goal"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        if isinstance(self.goal_dim, bool) or not isinstance(self.goal_dim, int) \
                or self.goal_dim < 0:
            raise ValueError(f"goal_dim must be an int >= 0, got {self.goal_dim!r}")
        if self.beta_goal > 0 and self.goal_dim == 0:
            raise ValueError("beta_goal > 0 decodes the goal: goal_dim must be > 0 (the size "
                             "of the goal the training data carries)")
        require_layers("goal_decoder_layers", self.goal_decoder_layers)
        require_positive("max_context_len", self.max_context_len)
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
