"""A ``craft finetune`` run's checkpoints: the policy (safetensors and its config), the belief
(``craft_model``'s format, at the checkpoint's top, so ``load_belief(RUN)`` finds it) and the
trainer state (optimisers, return scaler, every random-number state, the environments' draws),
so that ``--resume`` continues exactly; and the policy loaded back, frozen, for evaluation."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from craft_data.vector_env import MetaVectorEnv
from craft_model import BeliefModel, load_belief, save_belief
from craft_model.configuration_policy import PolicyConfig
from craft_model.modeling_policy import ActorCritic
from pipelines.rl.ppo import ReturnScaler
from pipelines.run_dir import last_checkpoint, new_checkpoint_dir, publish_checkpoint
from pipelines.training import TRAINER_STATE

POLICY_WEIGHTS = "policy.safetensors"
POLICY_CONFIG = "policy_config.json"


def reads_belief(policy_config: dict) -> bool:
    """Whether a policy (its ``policy_config.json``) takes a belief model's (mu, sigma): not
    a plain policy, nor an oracle's, which reads the goal."""
    return bool(policy_config.get("belief_dim", 0)) and (
        policy_config.get("belief_input", "belief") == "belief")


def is_oracle(policy_config: dict) -> bool:
    return policy_config.get("belief_input") == "goal"


@dataclass
class Learner:
    """Everything a checkpoint holds."""

    agent: ActorCritic
    optimizer: torch.optim.Optimizer
    belief: BeliefModel | None
    belief_optimizer: torch.optim.Optimizer | None
    scaler: ReturnScaler | None
    generator: torch.Generator  # minibatch order
    rng: np.random.Generator  # ELBO draws
    update: int = 0
    frames: int = 0
    experience_meta_episodes: int = 0


def save_checkpoint(run: Path, learner: Learner, venv: MetaVectorEnv) -> Path:
    tmp = new_checkpoint_dir(run, learner.update)
    if learner.belief is not None:  # at the top: load_belief(RUN) finds it
        save_belief(learner.belief, tmp)
    save_file({k: v.detach().cpu().contiguous() for k, v in learner.agent.state_dict().items()},
              str(tmp / POLICY_WEIGHTS))
    (tmp / POLICY_CONFIG).write_text(json.dumps(asdict(learner.agent.config), indent=2) + "\n")
    torch.save({
        "update": learner.update, "frames": learner.frames,
        "experience_meta_episodes": learner.experience_meta_episodes,
        "optimizer": learner.optimizer.state_dict(),
        "belief_optimizer": None if learner.belief_optimizer is None
        else learner.belief_optimizer.state_dict(),
        "scaler": None if learner.scaler is None else learner.scaler.state_dict(),
        "torch_rng": torch.get_rng_state(), "generator": learner.generator.get_state(),
        "numpy_rng": learner.rng.bit_generator.state, "env_rng": venv.rng_states(),
    }, tmp / TRAINER_STATE)
    return publish_checkpoint(run, tmp, learner.update)


def restore_checkpoint(run: Path, learner: Learner, venv: MetaVectorEnv,
                       device: torch.device) -> None:
    checkpoint = last_checkpoint(run)
    tensors = load_file(str(checkpoint / POLICY_WEIGHTS))
    learner.agent.load_state_dict(tensors)
    if learner.belief is not None:
        saved = load_belief(checkpoint, expected_type=learner.belief.model_type, device=device)
        learner.belief.load_state_dict(saved.state_dict())
    # our own file, written by this code: tensors and plain containers only
    state = torch.load(checkpoint / TRAINER_STATE, map_location="cpu", weights_only=True)
    learner.optimizer.load_state_dict(state["optimizer"])
    if learner.belief_optimizer is not None:
        learner.belief_optimizer.load_state_dict(state["belief_optimizer"])
    if learner.scaler is not None:
        learner.scaler.load_state_dict(state["scaler"])
    torch.set_rng_state(state["torch_rng"])
    learner.generator.set_state(state["generator"])
    learner.rng.bit_generator.state = state["numpy_rng"]
    venv.set_rng_states(state["env_rng"])
    learner.update, learner.frames = int(state["update"]), int(state["frames"])
    learner.experience_meta_episodes = int(state["experience_meta_episodes"])


def load_policy(run: Path, device: torch.device) -> tuple[ActorCritic, BeliefModel | None]:
    """The run's last policy (with its running normalisation) and belief, frozen."""
    checkpoint = last_checkpoint(run)
    config = PolicyConfig(**json.loads((checkpoint / POLICY_CONFIG).read_text()))
    agent = ActorCritic(config)
    agent.load_state_dict(load_file(str(checkpoint / POLICY_WEIGHTS)))
    belief = load_belief(checkpoint, device=device) if reads_belief(asdict(config)) else None
    if belief is not None and belief.config.latent_dim != config.belief_dim:
        raise ValueError(f"{run}: the policy takes a {config.belief_dim}-d belief, the belief "
                         f"gives {belief.config.latent_dim}")
    return agent.to(device).eval(), belief
