"""Frames/s of ``craft finetune`` against stable-baselines3's PPO on the same vector env.

    python bench/finetune_throughput.py [--num-envs 4] [--episodes-per-meta 10] [--updates 2]

Times, in one run and for the same environments (ML-10's training tasks, meta-episodes of
n_H x 500 steps, 2 environment processes):

  none         ``craft finetune --belief none`` (plain PPO, obs and return normalisation),
               every environment stepped in one batch (``--step-groups 1``, the default)
  none-2groups the same, the environments in 2 groups whose steps overlap (``--step-groups 2``)
  ray, ray-2groups  (with ``--ray``) ``none`` and ``none-2groups`` with ``--backend ray`` on a
               local Ray instance: the environment workers are actors, each step a Ray call
  craft        ``--belief craft --belief-mode frozen`` (the paper's sizes; the cost of a belief
               does not depend on its weights, so a freshly built one stands in), its step
               cache's dtype chosen by ``--belief-kv-dtype auto`` (the default; printed)
  craft-bf16, craft-fp32  the same with ``--belief-kv-dtype bfloat16`` and ``float32``
  craft-1thread  ``craft`` with its fused CPU step on one thread (``CraftBelief.step_threads
               = 1``), where ``craft`` steps its rows in as many threads as the process has
               cores, at most 2
  craft-ops    ``craft`` with the step run op by op in PyTorch, its attentions SDPA
               (``CraftBelief.step_kernel = "ops"``), the cache's dtype chosen by ``auto`` for
               it: the step without the fused CPU kernel, against which that is measured
  none+exp     ``--belief none`` writing RUN/experience/ as well (what the dataset costs)
  sb3          stable-baselines3's PPO (the same PPO settings and network, VecNormalize for the
               same normalisation, the same truncation bootstrapping) on an adapter of the same
               MetaVectorEnv; with torch's default threads and with 1 thread, the faster kept
  env only     the same MetaVectorEnv stepped with fixed random actions and no learner at all:
               the ceiling of any learner on it, so env-only / sb3 bounds none / sb3
  belief step  the frozen CRAFT belief stepped alone over one meta-episode of the same shape
               (``BeliefTracker``, the cache ``auto`` chooses, no environments), its step's
               threads as ``craft``'s and on one thread: its seconds per vector step b bound
               craft / none by t / (t + b), t = none's seconds per step

Each system first runs one update that is not timed: it starts the environment processes and
builds MetaWorld's environments as their tasks are first drawn (a cost that would otherwise fall
on whichever system runs first). Then ours are timed by their per-update seconds (rollout, PPO,
I/O), SB3 by the wall time of a further ``learn`` on the same env.
Goals: none >= 1.2 x sb3; craft >= 0.75 x none. Needs ``pip install -e .[bench]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def ours(out: Path, belief: str, args, experience: bool = False,
         kv_dtype: str = "auto", step_groups: int = 1, backend: str = "local",
         step_kernel: str = "auto", step_threads: int | None = None) -> float:
    from craft_model import build_belief, save_belief
    from craft_model.modeling_craft import CraftBelief
    from pipelines.rl.finetune import FinetuneConfig, finetune

    init, mode = None, "scratch"
    if belief != "none":
        init = str(save_belief(build_belief(belief, state_dim=39, action_dim=4),
                               out.with_name(out.name + "-init")))
        mode = "frozen"
    steps = args.num_envs * args.episodes_per_meta * 500
    # the run's belief is loaded in this process
    CraftBelief.step_kernel, CraftBelief.step_threads = step_kernel, step_threads
    try:
        run = finetune(FinetuneConfig(
            out=out, belief=belief, belief_init=init, belief_mode=mode, benchmark="ML10",
            frames=(args.updates + 1) * steps, num_envs=args.num_envs,
            episodes_per_meta=args.episodes_per_meta, workers=2, experience=experience,
            belief_kv_dtype=kv_dtype, step_groups=step_groups, backend=backend,
            checkpoint_every=args.updates, show_progress=False))
    finally:
        CraftBelief.step_kernel, CraftBelief.step_threads = "auto", None
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    timed = records[1:]  # the first update warms up
    seconds = sum(r["rollout_s"] + r["elbo_s"] + r["ppo_s"] + r["io_s"] + r["checkpoint_s"]
                  for r in timed)
    return (records[-1]["frames"] - records[0]["frames"]) / seconds


def sb3(args, threads: int | None) -> float:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

    from craft_data.benchmarks import load_benchmark
    from craft_data.vector_env import MetaVectorEnv

    class MetaVecEnvAdapter(VecEnv):
        """SB3's VecEnv over MetaVectorEnv: done only at a meta-episode's end, a truncation
        (``TimeLimit.truncated`` + ``terminal_observation``: SB3 bootstraps it as we do)."""

        def __init__(self, venv: MetaVectorEnv) -> None:
            self.venv = venv
            super().__init__(venv.num_envs,
                             gym.spaces.Box(-np.inf, np.inf, (39,), np.float32),
                             gym.spaces.Box(-1.0, 1.0, (4,), np.float32))

        def reset(self):
            return self.venv.reset()

        def step_async(self, actions) -> None:
            self._actions = actions

        def step_wait(self):
            step = self.venv.step(self._actions)
            infos = [{} for _ in range(self.num_envs)]
            obs = step.obs
            if step.meta_end.any():
                for i in np.flatnonzero(step.meta_end):
                    infos[i] = {"terminal_observation": step.final_obs[i],
                                "TimeLimit.truncated": True}
                obs = self.venv.reset()  # lockstep: all end together
            return obs, step.reward, step.meta_end.copy(), infos

        def close(self) -> None:
            self.venv.close()

        def get_attr(self, name, indices=None):
            return [None] * self.num_envs

        def set_attr(self, name, value, indices=None) -> None:
            pass

        def env_method(self, name, *a, indices=None, **kw):
            return [None] * self.num_envs

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * self.num_envs

    tasks = list(load_benchmark("ML10", "train", 50, 0))
    T = args.episodes_per_meta * 500
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    venv = MetaVecEnvAdapter(MetaVectorEnv(tasks, args.num_envs, 2, args.episodes_per_meta,
                                           500, seed=0))
    env = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=0.99)
    model = PPO("MlpPolicy", env, learning_rate=7e-4, n_steps=T,
                batch_size=args.num_envs * T // 10, n_epochs=2, gamma=0.99, gae_lambda=0.9,
                clip_range=0.1, ent_coef=1e-3, vf_coef=0.5, max_grad_norm=0.5,
                policy_kwargs=dict(net_arch=[256, 256], activation_fn=torch.nn.Tanh),
                device="cpu", seed=0, verbose=0)
    model.learn(total_timesteps=args.num_envs * T)  # the warm-up update
    frames = args.updates * args.num_envs * T
    start = time.perf_counter()
    model.learn(total_timesteps=frames, reset_num_timesteps=False)
    seconds = time.perf_counter() - start
    env.close()
    torch.set_num_threads(before)
    return frames / seconds


def env_only(args) -> float:
    """Frames/s of the vector env alone, stepped in lockstep with fixed random actions."""
    from craft_data.benchmarks import load_benchmark
    from craft_data.vector_env import MetaVectorEnv

    T = args.episodes_per_meta * 500
    actions = np.random.default_rng(0).uniform(-1, 1, (T, args.num_envs, 4)).astype(np.float32)
    with MetaVectorEnv(list(load_benchmark("ML10", "train", 50, 0)), args.num_envs, 2,
                       args.episodes_per_meta, 500, seed=0) as venv:
        venv.reset()
        for t in range(T):  # warm-up meta-episode: builds the tasks' environments
            venv.step(actions[t])
        start = time.perf_counter()
        for _ in range(args.updates):
            venv.reset()
            for t in range(T):
                venv.step(actions[t])
        seconds = time.perf_counter() - start
    return args.updates * args.num_envs * T / seconds


def belief_step_seconds(args, step_threads: int | None = None) -> tuple[float, str]:
    """Seconds per vector step of the frozen CRAFT belief alone over one meta-episode of
    ``num_envs`` rows (states drawn at random: the cost does not depend on the values), its
    cache in the dtype ``auto`` chooses, its step on ``step_threads`` threads (None: the
    default), and that dtype."""
    from craft_model import build_belief
    from pipelines.rl.rollout import BeliefTracker, kv_dtype, kv_dtype_name, torch_threads

    T = args.episodes_per_meta * 500
    belief = build_belief("craft", state_dim=39, action_dim=4).eval()
    belief.step_threads = step_threads
    rng = np.random.default_rng(0)
    states = torch.from_numpy(rng.normal(size=(T, args.num_envs, 39)).astype(np.float32))
    rewards = rng.uniform(0, 10, (T, args.num_envs)).astype(np.float32)
    ends = np.zeros((T, args.num_envs), bool)
    ends[499::500] = True
    no_action = np.zeros((args.num_envs, 4), np.float32)
    dtype = kv_dtype("auto", belief, args.num_envs, T)
    with torch_threads(1):
        tracker = BeliefTracker(belief, args.num_envs, torch.device("cpu"), dtype)
        start = time.perf_counter()
        for t in range(T):
            tracker.step(states[t])
            tracker.observe(rewards[t], ends[t], no_action)
        return (time.perf_counter() - start) / T, kv_dtype_name(dtype)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--episodes-per-meta", type=int, default=10)
    parser.add_argument("--updates", type=int, default=2)
    parser.add_argument("--ray", action="store_true", help="also time the Ray backend")
    args = parser.parse_args()
    frames = args.updates * args.num_envs * args.episodes_per_meta * 500
    print(f"{args.num_envs} envs x {args.episodes_per_meta} episodes x 500 steps, "
          f"{args.updates} timed updates = {frames:,} frames per system (after one warm-up "
          "update); 2 env processes", flush=True)
    rate: dict[str, float] = {}

    def record(name: str, value: float) -> None:
        """Print each system's rate as soon as it is timed: a run cut short still reports."""
        rate[name] = value
        print(f"{name:<14} {value:8,.0f} frames/s", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        record("none", ours(Path(tmp) / "none", "none", args))
        record("none-2groups", ours(Path(tmp) / "none-2groups", "none", args, step_groups=2))
        record("craft", ours(Path(tmp) / "craft", "craft", args))
        chosen = json.loads((Path(tmp) / "craft" / "config.json").read_text())[
            "belief_kv_dtype_chosen"]
        print(f"(craft: --belief-kv-dtype auto chose {chosen})", flush=True)
        record("craft-bf16", ours(Path(tmp) / "craft-bf16", "craft", args,
                                  kv_dtype="bfloat16"))
        record("craft-fp32", ours(Path(tmp) / "craft-fp32", "craft", args, kv_dtype="float32"))
        record("craft-1thread", ours(Path(tmp) / "craft-1thread", "craft", args,
                                     step_threads=1))
        record("craft-ops", ours(Path(tmp) / "craft-ops", "craft", args, step_kernel="ops"))
        chosen = json.loads((Path(tmp) / "craft-ops" / "config.json").read_text())[
            "belief_kv_dtype_chosen"]
        print(f"(craft-ops: --belief-kv-dtype auto chose {chosen})", flush=True)
        record("none+exp", ours(Path(tmp) / "none-exp", "none", args, experience=True))
        if args.ray:
            record("ray", ours(Path(tmp) / "ray", "none", args, backend="ray"))
            record("ray-2groups", ours(Path(tmp) / "ray-2", "none", args, step_groups=2,
                                       backend="ray"))
            import ray

            ray.shutdown()  # its processes would run beside SB3's timing
    sb3_default, sb3_one = sb3(args, None), sb3(args, 1)
    record("sb3", max(sb3_default, sb3_one))
    record("env only", env_only(args))
    b, b_dtype = belief_step_seconds(args)
    b_one, _ = belief_step_seconds(args, step_threads=1)
    print(f"(sb3 with torch's default {torch.get_num_threads()} threads {sb3_default:,.0f}, "
          f"with 1 thread {sb3_one:,.0f} frames/s)")
    t_none = args.num_envs / rate["none"]
    print(f"belief step alone {b * 1e3:.2f} ms per vector step ({b_dtype} cache; on one "
          f"thread {b_one * 1e3:.2f} ms); none {t_none * 1e3:.2f} ms")
    print(f"none / sb3      {rate['none'] / rate['sb3']:.2f}  (goal >= 1.2)")
    print(f"env only / sb3  {rate['env only'] / rate['sb3']:.2f}  (no learner on this env "
          "can exceed this / sb3)")
    print(f"none-2groups / sb3 {rate['none-2groups'] / rate['sb3']:.2f}  (2 overlapping groups)")
    print(f"craft / none    {rate['craft'] / rate['none']:.2f}  (goal >= 0.75)")
    print(f"t / (t + b)     {t_none / (t_none + b):.2f}  (craft / none if the belief step "
          "cost in the rollout what it costs alone)")
    print(f"craft-bf16 / none {rate['craft-bf16'] / rate['none']:.2f}  (the bfloat16 cache)")
    print(f"craft-fp32 / none {rate['craft-fp32'] / rate['none']:.2f}  (the float32 cache)")
    print(f"craft-1thread / none {rate['craft-1thread'] / rate['none']:.2f}  (the fused step "
          "on one thread)")
    print(f"craft-ops / none {rate['craft-ops'] / rate['none']:.2f}  (the step op by op, "
          "SDPA)")
    print(f"none+exp / none {rate['none+exp'] / rate['none']:.2f}  (the experience dataset)")
    if args.ray:
        print(f"ray / none      {rate['ray'] / rate['none']:.2f}  (Ray actors for workers)")
        print(f"ray-2groups / ray {rate['ray-2groups'] / rate['ray']:.2f}  (overlapping groups)")


if __name__ == "__main__":
    main()
