"""Configuration of CRAFT, the action-free transformer belief model ("craft", "craft-sd")."""

from __future__ import annotations

from dataclasses import dataclass

from craft_model.configuration_belief import BeliefConfig, require_positive

CROSS_KV = ("split", "joint")


@dataclass
class CraftConfig(BeliefConfig):
    """CRAFT sizes; defaults from the paper's hyperparameter table.

    `n_blocks` is the depth of each of the three stacks: state encoder, reward self-attention
    and the shifted state-reward cross-attention.

    `cross_kv` is what the cross-attention reads at each past position j: "split" (the
    paper's) takes keys from the state stream u^s_j and values from the reward stream u^r_j,
    so its output is a state-weighted average of reward features; "joint" takes both keys and
    values from [u^s_j ; u^r_j], so that the weights can depend on the rewards and the values
    carry the states: a reward-weighted average of where rewards were earned, which is what
    locating a hidden goal takes. `cross_rope` False leaves the cross-attention's queries and
    keys unrotated (the paper rotates them): where it looks is then decided by content alone,
    not by how far back a slot is. `reward_state` True makes each reward token (rho_t,
    reset_t, s_t), the reward earned with the state it was earned at, as a GRU's input is:
    the reward stream's self-attention then reads transitions, and its values can carry
    products of rewards and states (how the reward changed with where the arm went), which
    neither the paper's split streams nor the joint memory can form at one position.
    """

    d_model: int = 256
    n_blocks: int = 1
    n_heads: int = 4
    ffn_dim: int = 512
    state_embed_dim: int = 32
    reward_embed_dim: int = 16
    rope_base: float = 10_000.0
    cross_kv: str = "split"  # "split" (paper: keys u^s, values u^r) or "joint" ([u^s ; u^r])
    cross_rope: bool = True  # RoPE on the cross-attention's queries and keys (the paper's)
    reward_state: bool = False  # reward tokens (rho_t, reset_t, s_t); the paper's: (rho_t, reset_t)

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("d_model", "n_blocks", "n_heads", "ffn_dim", "state_embed_dim",
                     "reward_embed_dim", "rope_base"):
            require_positive(name, getattr(self, name))
        if self.cross_kv not in CROSS_KV:
            raise ValueError(
                f"cross_kv must be one of {', '.join(CROSS_KV)}, got {self.cross_kv!r}"
            )
        if self.d_model % self.n_heads:
            raise ValueError(
                f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})"
            )
        if (self.d_model // self.n_heads) % 2:
            raise ValueError(
                f"RoPE rotates pairs of dimensions: head size d_model / n_heads = "
                f"{self.d_model // self.n_heads} must be even"
            )
