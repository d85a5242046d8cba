"""What the goal recipe's CRAFT costs against the paper's CRAFT, both timed in one run.

    python bench/craft_reward_tokens.py [--batch 10] [--contexts 2 300 1000] [--threads 1]

The goal recipe builds CRAFT with reward tokens that carry their state, embedded as wide as the
model, the joint memory, a latent of 16 dimensions and rewards on the symlog scale
(``pipelines.pretrain.RECIPE_MODEL``); the paper's reward token is (rho_t, reset_t) through 16
hidden units, its cross-attention keys from the states and values from the rewards, its latent
5 dimensions, its rewards linear. Both get the recipe's objective, so the model is the only
difference. Timed, interleaved so that machine noise hits both alike:

  step    one incremental belief step as ``craft finetune`` runs it (a CPU's fused kernel,
          a bfloat16 cache), ``--batch`` rows, adding token T to a cache of T - 1 (T from
          ``--contexts``)
  update  one pretraining update (window sampling, ELBO forward and backward, Adam) of
          ``--update-batch`` windows of ``--update-context`` frames

It prints milliseconds of each side and their ratio (recipe / paper), and each side's
parameter count.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch
from belief_step import filled_cache, frames, median_time
from pretrain_throughput import synthetic_contexts, time_steps

from craft_data.contexts import sample_windows
from craft_model import build_belief
from pipelines.pretrain import RECIPE_MODEL, RECIPES
from pipelines.training import elbo_step, to_tensors

STATE_DIM = 39


def beliefs(max_context_len: int) -> dict[str, torch.nn.Module]:
    objective = RECIPES["goal"]
    return {name: build_belief("craft", STATE_DIM, 4, max_context_len=max_context_len,
                               **objective, **architecture).eval()
            for name, architecture in (("paper", {}), ("recipe", RECIPE_MODEL["goal"]["craft"]))}


def step_ms(belief, batch: int, context: int, repeats: int) -> float:
    device = torch.device("cpu")
    cache = filled_cache(belief, batch, context - 1, torch.bfloat16)
    states, rho, resets = frames(batch, 1, STATE_DIM, 500, device)
    resets.zero_()

    def step():
        belief.step(cache, states[:, 0], rho[:, 0], resets[:, 0])

    def rewind():
        cache.lengths.fill_(context - 1)

    return 1e3 * median_time(step, device, repeats, rewind)


def update_ms(belief, batch: int, context: int, steps: int) -> float:
    data = synthetic_contexts(40, context, 2)
    belief.train()
    optimizer = torch.optim.Adam(belief.parameters(), lr=1e-4)
    rng = np.random.default_rng(0)
    contexts = np.arange(data.num_contexts)
    device = torch.device("cpu")

    def update():
        window = sample_windows(data, contexts, batch, context, rng)
        elbo_step(belief, optimizer, to_tensors(window, device), device)

    return 1e3 * time_steps(update, steps, device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10, help="rows of the incremental step")
    parser.add_argument("--contexts", type=int, nargs="+", default=[2, 300, 1000])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--update-batch", type=int, default=8)
    parser.add_argument("--update-context", type=int, default=300)
    parser.add_argument("--update-steps", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    models = beliefs(max(*args.contexts, args.update_context, 1024))
    for name, belief in models.items():
        print(f"{name:>6}: {sum(p.numel() for p in belief.parameters()):,} parameters")
    print(f"{'timed':>8} {'T':>6} {'paper ms':>9} {'recipe ms':>10} {'recipe/paper':>12}")
    timed = [("step", T) for T in args.contexts] + [("update", args.update_context)]
    for what, T in timed:
        times: dict[str, list[float]] = {name: [] for name in models}
        for _ in range(args.rounds):
            for name, belief in models.items():
                times[name].append(
                    step_ms(belief.eval(), args.batch, T, args.repeats) if what == "step"
                    else update_ms(belief, args.update_batch, T, args.update_steps))
        paper, recipe = (statistics.median(times[n]) for n in ("paper", "recipe"))
        print(f"{what:>8} {T:>6} {paper:>9.3f} {recipe:>10.3f} {recipe / paper:>12.2f}")


if __name__ == "__main__":
    main()
