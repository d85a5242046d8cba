"""PPO's pieces against numbers computed by hand."""

from __future__ import annotations

import json
import math

import pytest
import torch

from pipelines.rl.ppo import PPOConfig, generalized_advantages, ppo_losses


def test_gae_bootstraps_truncation_and_stops_at_it():
    # one env, 4 steps; step 1 ends a meta-episode by truncation (V(s_2) = 5 bootstraps it)
    rewards = torch.tensor([[1.0], [2.0], [0.0], [1.0]])
    values = torch.tensor([[0.5], [1.0], [2.0], [1.5]])
    next_values = torch.tensor([[1.0], [5.0], [1.5], [3.0]])
    truncated = torch.tensor([[False], [True], [False], [False]])
    terminated = torch.zeros(4, 1, dtype=torch.bool)
    g, lam = 0.9, 0.5
    adv, ret = generalized_advantages(rewards, values, next_values, terminated, truncated, g, lam)
    d = [1 + g * 1.0 - 0.5, 2 + g * 5.0 - 1.0, 0 + g * 1.5 - 2.0, 1 + g * 3.0 - 1.5]
    a3 = d[3]
    a2 = d[2] + g * lam * a3
    a1 = d[1]  # truncated: nothing flows back from step 2
    a0 = d[0] + g * lam * a1
    assert adv[:, 0].tolist() == pytest.approx([a0, a1, a2, a3])
    assert ret[:, 0].tolist() == pytest.approx([a0 + 0.5, a1 + 1.0, a2 + 2.0, a3 + 1.5])


def test_gae_terminal_is_worth_nothing():
    rewards = torch.tensor([[1.0], [1.0]])
    values = torch.tensor([[0.0], [0.0]])
    next_values = torch.tensor([[7.0], [7.0]])
    terminated = torch.tensor([[True], [False]])
    adv, _ = generalized_advantages(rewards, values, next_values, terminated,
                                    torch.zeros(2, 1, dtype=torch.bool), 0.99, 0.95)
    assert adv[0, 0].item() == pytest.approx(1.0)  # no bootstrap, no carry from step 1
    assert adv[1, 0].item() == pytest.approx(1.0 + 0.99 * 7.0)


def test_episode_end_inside_a_meta_episode_is_not_terminal():
    # with neither flag set, rewards and values flow across what was an episode boundary
    rewards = torch.tensor([[0.0], [10.0]])
    values = torch.zeros(2, 1)
    next_values = torch.zeros(2, 1)
    none = torch.zeros(2, 1, dtype=torch.bool)
    adv, _ = generalized_advantages(rewards, values, next_values, none, none, 0.5, 1.0)
    assert adv[0, 0].item() == pytest.approx(0.5 * 10.0)


def test_clipped_surrogate_by_hand():
    config = PPOConfig(preset="craft", clip=0.1, entropy_coef=0.01, value_coef=0.5,
                       normalize_advantages=False)  # the squared-error value loss
    old = torch.zeros(3)
    new = torch.log(torch.tensor([1.5, 0.5, 1.05]))  # ratios 1.5, 0.5, 1.05
    adv = torch.tensor([1.0, -2.0, 3.0])
    out = ppo_losses(new, old, adv, new_values=torch.tensor([1.0, 2.0, 3.0]),
                     returns=torch.tensor([0.0, 2.0, 5.0]), entropy=torch.tensor([1.0, 2.0, 3.0]),
                     config=config)
    # per sample: max(-A r, -A clip(r)): 1.5 -> clip 1.1: max(-1.5, -1.1) = -1.1;
    # 0.5 -> 0.9: max(1.0, 1.8) = 1.8; 1.05 inside: -3.15
    policy = (-1.1 + 1.8 - 3.15) / 3
    value = 0.5 * (1 + 0 + 4) / 3
    assert out["policy_loss"].item() == pytest.approx(policy)
    assert out["value_loss"].item() == pytest.approx(value)
    assert out["loss"].item() == pytest.approx(policy + 0.5 * value - 0.01 * 2.0)
    assert out["clip_fraction"].item() == pytest.approx(2 / 3)
    kl = ((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5)) + (0.05 - math.log(1.05))) / 3
    assert out["approx_kl"].item() == pytest.approx(kl)


def test_config_rejects_nonsense():
    with pytest.raises(ValueError, match="gamma must be in"):
        PPOConfig(gamma=1.5)
    with pytest.raises(ValueError, match="clip must be positive"):
        PPOConfig(clip=0)
    with pytest.raises(ValueError, match="unknown PPO preset 'cleanrl'; valid: craft, sdvt"):
        PPOConfig(preset="cleanrl")
    with pytest.raises(ValueError, match="value_loss must be one of mse, clipped_huber"):
        PPOConfig(value_loss="huber")
    with pytest.raises(ValueError, match="std_range must be"):
        PPOConfig(std_range=(1.5, 0.5))


def test_presets_fill_what_is_not_given():
    craft, sdvt = PPOConfig(preset="craft"), PPOConfig()
    assert (craft.update_epochs, craft.value_loss, craft.adam_eps, craft.std_range,
            craft.normalize_belief) == (2, "mse", 1e-5, (), False)
    assert (sdvt.update_epochs, sdvt.value_loss, sdvt.adam_eps, sdvt.std_range,
            sdvt.normalize_belief) == (5, "clipped_huber", 1e-8, (0.5, 1.5), True)
    # the paper's table is the same in both
    for name in ("lr", "gamma", "gae_lambda", "clip", "entropy_coef", "num_minibatches"):
        assert getattr(craft, name) == getattr(sdvt, name)
    assert PPOConfig(preset="sdvt", update_epochs=3).update_epochs == 3  # a flag beats it


def test_clipped_huber_value_loss_by_hand():
    config = PPOConfig(preset="sdvt", clip=0.1)
    old = torch.tensor([0.0, 1.0, 2.0])
    new = torch.tensor([0.5, 1.05, 4.0])
    returns = torch.tensor([0.3, 3.0, 2.5])
    out = ppo_losses(torch.zeros(3), torch.zeros(3), torch.ones(3), new, returns,
                     torch.zeros(3), config, old_values=old)

    def huber(x):
        return 0.5 * x * x if abs(x) < 1 else abs(x) - 0.5

    # sample 0: |0.5-0.3| vs clipped 0.1: |0.1-0.3|; 1: inside the clip; 2: 4.0 -> 2.1
    per_sample = [max(huber(0.2), huber(-0.2)), huber(1.05 - 3.0),
                  max(huber(1.5), huber(2.1 - 2.5))]
    assert out["value_loss"].item() == pytest.approx(0.5 * sum(per_sample) / 3)
    with pytest.raises(ValueError, match="needs the rollout's values"):
        ppo_losses(torch.zeros(3), torch.zeros(3), torch.ones(3), new, returns, torch.zeros(3),
                   config)


def test_a_run_from_before_the_presets_resumes_as_the_craft_preset(tmp_path):
    from pipelines.rl.finetune import RESUME_BEFORE, RESUME_IDENTITY, FinetuneConfig
    from pipelines.run_dir import check_same_settings

    config = FinetuneConfig(out=tmp_path, belief="none", frames=48, num_envs=2,
                            episodes_per_meta=2, max_steps=12, ppo={"preset": "craft"})
    old = config.to_json()
    old["ppo"] = {k: v for k, v in old["ppo"].items()
                  if k not in ("preset", "value_loss", "adam_eps", "std_range",
                               "normalize_belief")}
    (tmp_path / "config.json").write_text(json.dumps(old))
    check_same_settings(tmp_path, config.to_json(), RESUME_IDENTITY, RESUME_BEFORE)
    sdvt = FinetuneConfig(out=tmp_path, belief="none", frames=48, num_envs=2,
                          episodes_per_meta=2, max_steps=12, ppo={"preset": "sdvt"})
    with pytest.raises(ValueError, match="other settings: ppo"):
        check_same_settings(tmp_path, sdvt.to_json(), RESUME_IDENTITY, RESUME_BEFORE)

