"""``craft finetune`` on real MetaWorld environments, at a tiny scale."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import REPO, craft_killed_when, invoke_craft, tiny_sizes
from safetensors.torch import load_file

from craft_data.benchmarks import load_benchmark
from craft_data.vector_env import MetaVectorEnv
from craft_model import build_belief, load_belief, save_belief
from pipelines.rl.checkpoints import load_policy
from pipelines.rl.finetune import (
    FinetuneConfig,
    build_agent,
    cache_dtype,
    config_from,
    finetune,
)
from pipelines.rl.ppo import PPOConfig, ReturnScaler, ppo_step
from pipelines.rl.rollout import PolicyActor, play

CPU = torch.device("cpu")
# 2 envs x 2 episodes x 12 steps = 48 frames per update
TINY = dict(benchmark="reach-v3", num_envs=2, episodes_per_meta=2, max_steps=12, workers=1,
            checkpoint_every=1, show_progress=False)


def tiny_belief(model: str = "craft", state_dim: int = 39):
    torch.manual_seed(0)
    return build_belief(model, state_dim=state_dim, action_dim=4, **tiny_sizes(model)).eval()


@pytest.fixture(scope="module")
def reach_tasks():
    return list(load_benchmark("reach-v3", "train", 5, 0))


@pytest.mark.parametrize("step_groups", [1, 2])
def test_belief_context_spans_the_meta_episode_and_is_cleared_after(reach_tasks, step_groups):
    belief = tiny_belief()
    agent = build_agent(belief)
    with MetaVectorEnv(reach_tasks, num_envs=3, workers=2, episodes_per_meta=3,
                       max_steps=8) as venv:
        actor = PolicyActor(agent, belief, CPU, sample=True)
        first = play(venv, actor, step_groups=step_groups)
        second = play(venv, actor, step_groups=step_groups)
    T = 24
    resets = torch.zeros(3, T, dtype=torch.bool)
    resets[:, ::8] = True
    for rollout in (first, second):
        states = torch.from_numpy(rollout.states).transpose(0, 1)  # (N, T, S)
        rewards = torch.from_numpy(rollout.rewards).transpose(0, 1)
        arrival = torch.nn.functional.pad(rewards[:, :-1], (1, 0)).masked_fill(resets, 0.0)
        with torch.no_grad():
            mu, std = belief.infer(states, arrival, resets)
        stepped = torch.from_numpy(rollout.beliefs).transpose(0, 1)  # (N, T, 2L)
        # one context over the whole meta-episode, its episode resets included ...
        torch.testing.assert_close(stepped, torch.cat([mu, std], -1), atol=1e-5, rtol=1e-5)
        # ... and a fresh one for the next meta-episode: the prior at its first state
        assert torch.all(stepped[:, 0, :5] == 0) and torch.all(stepped[:, 0, 5:] == 1)
    assert not np.allclose(first.beliefs[1:], 0)


@pytest.mark.parametrize("step_groups", [1, 2])
def test_a_smoothed_belief_reaches_the_agent_as_its_meta_episodes_moving_average(
        reach_tasks, step_groups):
    belief = tiny_belief()
    a = 0.6
    agent = build_agent(belief, PPOConfig(belief_smoothing=a))
    assert agent.config.belief_smoothing == a
    with MetaVectorEnv(reach_tasks, num_envs=3, workers=2, episodes_per_meta=2,
                       max_steps=8) as venv:
        actor = PolicyActor(agent, belief, CPU, sample=True)
        rollouts = [play(venv, actor, step_groups=step_groups) for _ in range(2)]
    T = 16
    resets = torch.zeros(3, T, dtype=torch.bool)
    resets[:, ::8] = True
    for rollout in rollouts:
        states = torch.from_numpy(rollout.states).transpose(0, 1)  # (N, T, S)
        rewards = torch.from_numpy(rollout.rewards).transpose(0, 1)
        arrival = torch.nn.functional.pad(rewards[:, :-1], (1, 0)).masked_fill(resets, 0.0)
        with torch.no_grad():
            raw = torch.cat(belief.infer(states, arrival, resets), -1)  # (N, T, 2L)
        average = [raw[:, 0]]  # restarted by each meta-episode, carried across its resets
        for t in range(1, T):
            average.append(a * average[-1] + (1 - a) * raw[:, t])
        stepped = torch.from_numpy(rollout.beliefs).transpose(0, 1)
        torch.testing.assert_close(stepped, torch.stack(average, 1), atol=1e-5, rtol=1e-5)
        assert not torch.allclose(stepped[:, 1:], raw[:, 1:], atol=1e-3)


def test_groups_stepped_apart_roll_out_what_lockstep_does(reach_tasks):
    belief = tiny_belief("varibad")  # a model that reads the executed actions too
    agent = build_agent(belief)
    rollouts = []
    for groups in (1, 2):
        with MetaVectorEnv(reach_tasks, num_envs=4, workers=2, episodes_per_meta=2,
                           max_steps=6, seed=1) as venv:
            rollouts.append(play(venv, PolicyActor(agent, belief, CPU), step_groups=groups))
    lockstep, piped = rollouts
    for name in ("states", "goals", "rewards", "success", "episode_end", "bootstrap_value",
                 "beliefs", "actions", "executed", "values"):
        np.testing.assert_allclose(getattr(piped, name), getattr(lockstep, name), atol=1e-5,
                                   err_msg=name)
    assert piped.tasks == lockstep.tasks


def test_no_ppo_gradient_reaches_the_belief(reach_tasks):
    belief = tiny_belief()
    agent = build_agent(belief)
    with MetaVectorEnv(reach_tasks, num_envs=2, workers=1, episodes_per_meta=2,
                       max_steps=6) as venv:
        rollout = play(venv, PolicyActor(agent, belief, CPU, sample=True))
    # even beliefs computed with gradients on (infer, not step) must not carry PPO's back
    states = torch.from_numpy(rollout.states).transpose(0, 1)
    resets = torch.zeros(2, 12, dtype=torch.bool)
    resets[:, ::6] = True
    mu, std = belief.infer(states, torch.zeros(2, 12), resets)
    assert mu.requires_grad
    beliefs = torch.cat([mu, std], -1).transpose(0, 1).reshape(24, -1)
    before = {k: v.clone() for k, v in belief.state_dict().items()}
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-3)
    from pipelines.rl.ppo import ppo_update

    losses = ppo_update(agent, optimizer, PPOConfig(num_minibatches=2),
                        torch.from_numpy(rollout.states).reshape(24, -1), beliefs,
                        torch.from_numpy(rollout.actions).reshape(24, -1),
                        torch.from_numpy(rollout.logprobs).reshape(-1), torch.randn(24),
                        torch.randn(24), old_values=torch.from_numpy(rollout.values).reshape(-1))
    assert np.isfinite(losses["loss"])
    for name, p in belief.named_parameters():
        assert p.grad is None or torch.all(p.grad == 0), name
    for k, v in belief.state_dict().items():
        assert torch.equal(v, before[k]), k
    # the update did change the agent (the isolation above is not for want of learning) ...
    actor_before = [p.detach().clone() for p in agent.actor.parameters()]
    ppo_step(agent, optimizer, rollout, ReturnScaler(0.99), PPOConfig(num_minibatches=2), CPU,
             torch.Generator().manual_seed(0))
    assert any(not torch.equal(a, p) for a, p in zip(actor_before, agent.actor.parameters(),
                                                     strict=True))
    # ... and ppo_step, which reads the rollout's stored beliefs, left the belief alone too
    for name, p in belief.named_parameters():
        assert p.grad is None or torch.all(p.grad == 0), name


def test_frozen_belief_stays_bit_identical(tmp_path):
    init = save_belief(tiny_belief(), tmp_path / "pretrained")
    run = finetune(FinetuneConfig(out=tmp_path / "run", belief="craft", belief_init=str(init),
                                  belief_mode="frozen", frames=96, **TINY))
    original, after = load_file(str(init / "model.safetensors")), load_belief(run).state_dict()
    assert set(original) == set(after)
    for k in original:
        assert torch.equal(original[k], after[k]), k
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2] and lines[-1]["frames"] == 96
    assert "elbo_loss" not in lines[-1] and lines[-1]["elbo_s"] < 1e-3
    # resuming a finished run changes nothing, and leaves its experience dataset complete
    from craft_data.collection_store import collection_status

    finetune(FinetuneConfig(out=run, belief="craft", belief_init=str(init), belief_mode="frozen",
                            frames=96, resume=True, **TINY))
    assert [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()] == lines
    assert collection_status(run / "experience").complete


def test_a_run_keeps_its_belief_smoothing_for_evaluation_and_resume(tmp_path):
    init = save_belief(tiny_belief(), tmp_path / "pretrained")
    settings = dict(belief="craft", belief_init=str(init), belief_mode="frozen", frames=48,
                    experience=False, **TINY)
    run = finetune(FinetuneConfig(out=tmp_path / "run", ppo={"belief_smoothing": 0.8},
                                  **settings))
    config = json.loads((run / "config.json").read_text())
    assert config["ppo"]["belief_smoothing"] == 0.8
    assert config["policy_config"]["belief_smoothing"] == 0.8
    agent, belief = load_policy(run, CPU)  # what craft evaluate plays
    assert PolicyActor(agent, belief, CPU).smoothing == 0.8
    with pytest.raises(ValueError, match="other settings: ppo"):
        finetune(FinetuneConfig(out=run, resume=True, **{**settings, "frames": 96}))


def test_auto_kv_dtype_is_timed_at_the_start_and_kept_on_resume(tmp_path):
    init = save_belief(tiny_belief(), tmp_path / "pretrained")
    config = FinetuneConfig(out=tmp_path / "run", belief="craft", belief_init=str(init),
                            belief_mode="frozen", frames=48, experience=False, **TINY)
    assert config.belief_kv_dtype == "auto"
    run = finetune(config)
    saved = json.loads((run / "config.json").read_text())
    assert saved["belief_kv_dtype_chosen"] in ("bfloat16", "float32")
    # as if the run had started on a machine where the other dtype was the faster
    other = {"bfloat16": "float32", "float32": "bfloat16"}[saved["belief_kv_dtype_chosen"]]
    (run / "config.json").write_text(json.dumps({**saved, "belief_kv_dtype_chosen": other}))
    belief = load_belief(init)
    resumed = replace(config, resume=True)
    assert cache_dtype(resumed, belief, resumed=True) is getattr(torch, other)
    # a dtype given on resume is used as given; a new run is timed again
    assert cache_dtype(replace(resumed, belief_kv_dtype="float32"), belief, True) is torch.float32
    assert cache_dtype(config, belief, resumed=False) in (torch.bfloat16, torch.float32)
    assert cache_dtype(replace(config, belief="none", belief_init=None, belief_mode="scratch"),
                       None, resumed=False) is None


def read_metrics(run):
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


LEARNED = ("return", "success", "final_return", "loss", "policy_loss", "value_loss",
           "elbo_loss", "elbo_reward_mse", "task_success", "frames", "step")


def test_tiny_run_writes_everything_and_a_killed_run_resumes_exactly(tmp_path):
    """kill -9 at some moment after the first checkpoint, --resume: the same run."""
    args = ["--belief", "craft", "--belief-mode", "scratch", "--frames", "144",
            "--benchmark", "reach-v3", "--num-envs", "2", "--episodes-per-meta", "2",
            "--max-steps", "12", "--workers", "1", "--checkpoint-every", "1", "--quiet",
            "--elbo", "updates=2", "--elbo", "batch_size=2",
            # two separate runs compared to the bit: `auto` may time its way to another dtype
            # in each where the two are level
            "--belief-kv-dtype", "float32",
            *[f"--model={k}={v}" for k, v in tiny_sizes("craft").items()]]
    whole = tmp_path / "whole"
    assert invoke_craft("finetune", "--out", whole, *args).exit_code == 0

    killed = tmp_path / "killed"
    # killed once its first checkpoint is there, before it finishes (else it fails)
    with craft_killed_when(["finetune", "--out", killed, *args], killed,
                           lambda o: (o / "checkpoints" / "last").exists()):
        assert not (killed / "checkpoints" / "step-0000003").exists()  # it did not finish
        result = invoke_craft("finetune", "--out", killed, *args, "--resume")
    assert result.exit_code == 0, result.output

    a, b = read_metrics(whole), read_metrics(killed)
    assert [r["step"] for r in b] == [1, 2, 3]
    for ra, rb in zip(a, b, strict=True):
        for k in LEARNED:
            assert ra[k] == rb[k], (ra["step"], k)
    wa, wb = (load_file(str(r / "checkpoints" / "last" / "policy.safetensors"))
              for r in (whole, killed))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # the run's belief, its config, TensorBoard events, and the experience as LeRobot data
    config = json.loads((whole / "config.json").read_text())
    assert config["belief"] == "craft" and config["updates"] == 3
    assert load_belief(killed).model_type == "craft"
    assert list((killed / "tensorboard").iterdir())
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from craft_data.contexts import load_contexts
    from craft_data.lerobot_io import VIDEO_BACKEND

    for run in (whole, killed):
        dataset = LeRobotDataset("local/experience", root=run / "experience",
                                 video_backend=VIDEO_BACKEND)
        assert dataset.meta.total_episodes == 3 * 2 * 2 and dataset.meta.total_frames == 144
        assert "action" in dataset.meta.features
    data = [load_contexts([r / "experience"], with_actions=True) for r in (whole, killed)]
    assert data[0].num_contexts == 6 and set(data[0].context_lengths) == {24}
    assert np.array_equal(data[0].states, data[1].states)
    assert np.array_equal(data[0].actions, data[1].actions)
    assert np.all(data[0].states[:, 36:39] == 0)
    assert invoke_craft("info", killed / "experience").exit_code == 0


def test_plain_ppo_and_evaluation(tmp_path):
    run = finetune(FinetuneConfig(out=tmp_path / "none", belief="none", frames=48,
                                  eval_every=1, experience=False, **TINY))
    record = read_metrics(run)[0]
    for key in ("frames", "sps", "return", "success", "final_success", "task_success",
                "eval_train_success", "eval_test_success", "eval_test_return"):
        assert key in record, key
    assert record["task_success"].keys() == {"reach-v3"}
    assert not (run / "experience").exists()
    assert not (run / "checkpoints" / "last" / "model.safetensors").exists()


def test_config_file_and_flags(tmp_path):
    path = tmp_path / "ml10.toml"
    path.write_text('[finetune]\nbelief = "gru"\nframes = 96\nnum_envs = 2\n'
                    'episodes_per_meta = 2\nmax_steps = 12\n[finetune.ppo]\nclip = 0.2\n')
    config = config_from({"out": tmp_path / "r", "frames": 192, "ppo": {"lr": 1e-4}}, path)
    assert config.belief == "gru" and config.frames == 192 and config.num_envs == 2
    assert config.ppo.clip == 0.2 and config.ppo.lr == 1e-4 and config.ppo.gamma == 0.99
    shipped = config_from({"out": tmp_path / "p"}, REPO / "configs" / "paper_ml10.toml")
    assert shipped.ppo == PPOConfig() and shipped.episodes_per_meta == 10
    path.write_text("[finetune]\nframez = 3\n")
    with pytest.raises(ValueError, match="unknown options"):
        config_from({"out": tmp_path / "r"}, path)


@pytest.mark.parametrize("case", ["wrong_model", "wrong_obs", "no_init", "few_frames",
                                  "scratch_with_init", "smoothing_no_belief", "smoothing_of_1"])
def test_bad_input_fails_before_any_environment(tmp_path, case):
    good = save_belief(tiny_belief("gru"), tmp_path / "gru")
    small = save_belief(tiny_belief("craft", state_dim=10), tmp_path / "small")
    args = {
        "wrong_model": ["--belief", "craft", "--belief-init", good, "--belief-mode", "frozen"],
        "wrong_obs": ["--belief", "craft", "--belief-init", small, "--belief-mode", "frozen"],
        "no_init": ["--belief", "craft", "--belief-mode", "finetune"],
        "few_frames": ["--belief", "none", "--frames", "100"],
        "scratch_with_init": ["--belief", "gru", "--belief-init", good],
        "smoothing_no_belief": ["--belief", "none", "--ppo", "belief_smoothing=0.5"],
        "smoothing_of_1": ["--belief", "gru", "--ppo", "belief_smoothing=1"],
    }[case]
    expected = {"wrong_model": "'gru' belief model, expected 'craft'", "wrong_obs": "10-d",
                "no_init": "needs pretrained weights", "few_frames": "less than one update",
                "scratch_with_init": "random weights", "smoothing_no_belief": "has none",
                "smoothing_of_1": "belief_smoothing must be in [0, 1)"}[case]
    start = time.perf_counter()
    result = invoke_craft("finetune", "--out", tmp_path / "run", *args, "--quiet")
    assert result.exit_code == 2
    assert expected in result.output and "Traceback" not in result.output
    assert result.output.startswith("error: ") and result.output.count("\n") == 1
    assert not (tmp_path / "run").exists()
    assert time.perf_counter() - start < 20  # no environment process was started (~5 s each)


def test_return_scaler_by_hand():
    scaler = ReturnScaler(gamma=0.5)
    rewards = torch.tensor([[1.0], [1.0], [1.0]])
    scaled = scaler(rewards)
    returns = np.array([1.0, 1.5, 1.75])  # G_t = 0.5 G_{t-1} + r_t
    std = np.sqrt(returns.var() * 3 / (3 + 1e-8))
    assert scaled[:, 0].tolist() == pytest.approx((1 / std,) * 3, rel=1e-5)


def test_experience_rolls_back_to_what_the_checkpoint_saw(tmp_path):
    """A kill between the experience commit and the checkpoint: resume drops the extra data."""
    from pipelines.rl.experience import Experience
    from pipelines.rl.finetune import experience_settings
    from pipelines.rl.rollout import Rollout, executed_action

    config = FinetuneConfig(out=tmp_path / "run", belief="none", frames=48, **TINY)
    T, N = 24, 2
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(T, N, 4)).astype(np.float32)
    rollout = Rollout(
        states=rng.normal(size=(T, N, 39)).astype(np.float32),
        goals=np.ones((T, N, 3), np.float32),
        rewards=rng.random((T, N)).astype(np.float32), success=np.zeros((T, N), bool),
        episode_end=np.zeros((T, N), bool), tasks=["reach-v3"] * N, variations=np.arange(N),
        actions=actions, executed=executed_action(actions),
        logprobs=np.zeros((T, N), np.float32), values=np.zeros((T, N), np.float32),
        bootstrap_value=np.zeros(N, np.float32))
    settings = experience_settings(config)
    experience = Experience.open(config.out, settings, 0)
    experience.append(rollout, 2)
    assert experience.commit(final=False) == 2  # checkpoint 1 records 2
    experience.append(rollout, 2)
    assert experience.commit(final=False) == 4  # ... killed before checkpoint 2
    resumed = Experience.open(config.out, settings, 2)
    assert resumed.store.written == 2
    resumed.append(rollout, 2)
    assert resumed.commit(final=True) == 4
    from craft_data.contexts import load_contexts

    data = load_contexts([config.out / "experience"])
    assert data.num_contexts == 4 and np.allclose(data.states[:24], rollout.states[:, 0])
