"""Gymnasium wrappers: n_H episodes as one meta-episode, and the belief in the observation,
stepped incrementally with the numbers of ``infer``; stable-baselines3's PPO trains on them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import tiny_sizes

from craft_data.gym_wrappers import MetaEpisode, metaworld_meta_env
from craft_model import arrival_rewards, build_belief, save_belief
from pipelines.gym_belief import BeliefObservation

N_H, H = 3, 12


def tiny_belief(name: str = "craft"):
    torch.manual_seed(0)
    belief = build_belief(name, state_dim=39, action_dim=4, **tiny_sizes(name))
    belief.set_normalization(torch.zeros(39), torch.full((39,), 0.5), 0.5, 2.0)
    return belief.eval()


def play(env, seed: int = 0):
    """One meta-episode with random actions: every observation returned, the rewards, the
    info of each, the actions."""
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    observations, rewards, infos, actions = [obs], [], [info], []
    while True:
        action = rng.uniform(-1.2, 1.2, 4).astype(np.float32)  # beyond the bounds: clipped
        obs, reward, terminated, truncated, info = env.step(action)
        assert not terminated
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        actions.append(action)
        if truncated:
            return np.array(observations), np.array(rewards), infos, np.array(actions)


def test_n_h_episodes_of_one_variation_are_one_meta_episode():
    env = metaworld_meta_env("reach-v3", episodes_per_meta=N_H, max_steps=H, variations=5)
    assert isinstance(env, MetaEpisode)
    observations, rewards, infos, _ = play(env)
    assert len(rewards) == N_H * H  # truncated only at the end of the last inner episode
    starts = [i for i, info in enumerate(infos) if info["episode_start"]]
    assert starts == [0, H, 2 * H]
    assert [infos[i]["episode_in_meta"] for i in starts] == [0, 1, 2]
    assert infos[-1]["episode_in_meta"] == N_H - 1
    assert {info["task_index"] for info in infos} == {infos[0]["task_index"]}
    # the inner resets start the same variation again: the same first state (ML1 variations
    # fix the initial positions), and the ended episode's last state is kept
    np.testing.assert_allclose(observations[H], observations[0])
    assert "final_observation" in infos[H] and not np.allclose(infos[H]["final_observation"],
                                                                observations[H])
    assert np.all(observations[:, 36:39] == 0)  # the goal hidden
    # each reset draws a variation; the seed decides which
    drawn = {env.reset(seed=s)[1]["task_index"] for s in range(8)}
    assert len(drawn) > 1
    assert env.reset(seed=3)[1]["task_index"] == env.reset(seed=3)[1]["task_index"]


@pytest.mark.parametrize("name", ["craft", "varibad"])
def test_the_wrappers_beliefs_equal_infer_over_the_meta_episode(name, tmp_path):
    belief = tiny_belief(name)
    saved = save_belief(belief, tmp_path / "belief")
    env = BeliefObservation(metaworld_meta_env("reach-v3", episodes_per_meta=N_H, max_steps=H),
                            saved)  # as load_belief reads it: a checkpoint directory
    latent = belief.config.latent_dim
    assert env.observation_space.shape == (39 + 2 * latent,)
    observations, rewards, infos, actions = play(env)
    assert observations.dtype == np.float32
    assert env.observation_space.contains(observations[0])
    states = torch.from_numpy(observations[:, :39].copy())[None]
    resets = torch.tensor([info["episode_start"] for info in infos])[None]
    next_rewards = torch.from_numpy(np.r_[rewards, 0.0].astype(np.float32))[None]
    taken = torch.from_numpy(np.r_[np.clip(actions, -1, 1), np.zeros((1, 4))].astype(
        np.float32))[None]
    mu, std = belief.infer(states, arrival_rewards(next_rewards, resets), resets, taken)
    torch.testing.assert_close(torch.from_numpy(observations[:, 39:39 + latent]), mu[0],
                               atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(torch.from_numpy(observations[:, 39 + latent:]), std[0],
                               atol=1e-5, rtol=1e-4)
    assert not torch.allclose(mu[0, -1], mu[0, 1])  # the belief moved

    # reset clears the context: a new meta-episode starts from the prior
    first, _ = env.reset(seed=1)
    np.testing.assert_array_equal(first[39:], np.r_[np.zeros(latent), np.ones(latent)])


def test_the_wrapper_smooths_the_belief_as_finetune_does():
    belief, a = tiny_belief("craft"), 0.7
    raw_env, smooth_env = (
        BeliefObservation(metaworld_meta_env("reach-v3", episodes_per_meta=N_H, max_steps=H),
                          belief, smoothing=smoothing) for smoothing in (0.0, a))
    raw, smoothed = play(raw_env)[0], play(smooth_env)[0]  # the same seeded meta-episode
    np.testing.assert_array_equal(smoothed[:, :39], raw[:, :39])
    average = [raw[0, 39:]]
    for t in range(1, len(raw)):
        average.append(a * average[-1] + (1 - a) * raw[t, 39:])
    np.testing.assert_allclose(smoothed[:, 39:], np.stack(average), atol=1e-6)
    assert not np.allclose(smoothed[2:, 39:], raw[2:, 39:], atol=1e-4)
    first, _ = smooth_env.reset(seed=1)  # restarted: the prior again
    np.testing.assert_array_equal(first[39:], raw[0, 39:])
    with pytest.raises(ValueError, match=r"smoothing must be in \[0, 1\)"):
        BeliefObservation(metaworld_meta_env("reach-v3", episodes_per_meta=1, max_steps=5),
                          belief, smoothing=1.0)


def test_a_belief_of_another_state_size_is_refused():
    belief = build_belief("gru", state_dim=7, **tiny_sizes("gru"))
    with pytest.raises(ValueError, match="the belief reads 7-d states"):
        BeliefObservation(metaworld_meta_env("reach-v3", episodes_per_meta=1, max_steps=5),
                          belief)


def test_stable_baselines3_ppo_trains_on_the_wrapped_ml1_env():
    from stable_baselines3 import PPO

    env = BeliefObservation(metaworld_meta_env("reach-v3", episodes_per_meta=2, max_steps=20,
                                               variations=3), tiny_belief())
    # (SB3's check_env is left out: MetaWorld defines compute_reward, which it takes for a
    # goal-conditioned env)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=2, seed=0,
                device="cpu", verbose=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=192)  # 3 rollouts of 64 steps, 3 updates
    assert model.num_timesteps == 192 and model._n_updates == 3 * 2
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters(),
                                                    strict=True))
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (4,)
