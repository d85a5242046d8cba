"""Cost of one incremental belief `step` against a full `infer` of the same context.

    python bench/belief_step.py --context 5000 --batch 1 10 [--kv-dtype float32 bfloat16]

For each batch size: fill a cache with context-1 steps, then time step number `context` (on a
copy of the filled cache, so every repeat sees the same 4,999 cached tokens) and a full `infer`
over all `context` frames, check that both give the same beliefs, and print the ratio. Each
`--kv-dtype` is the dtype of the step's cached keys and values (`BeliefModel.start`); its rows
show the step's cost and its largest difference from the float32 `infer`. Default model sizes
are the paper's (CRAFT: d 256, 1 block, 4 heads, FFN 512).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from craft_model import arrival_rewards, build_belief


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, repeats: int) -> float:
    """Median wall time of fn() in seconds, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench(model: str, context: int, batch: int, device: torch.device, repeats: int,
          state_dim: int, action_dim: int, episode: int,
          kv_dtype: torch.dtype | None = None) -> dict:
    torch.manual_seed(0)
    belief = build_belief(model, state_dim, action_dim,
                          max_context_len=max(context, 10_000)).to(device).eval()
    states = (torch.randn(batch, context, state_dim) * 0.05).cumsum(1).to(device)
    actions = (torch.rand(batch, context, action_dim) * 2 - 1).to(device)
    resets = torch.zeros(batch, context, dtype=torch.bool, device=device)
    resets[:, ::episode] = True
    rho = arrival_rewards(torch.rand(batch, context, device=device), resets)

    with torch.inference_mode():
        infer_s = timed(lambda: belief.infer(states, rho, resets, actions), device, repeats)
        mu_full, std_full = belief.infer(states, rho, resets, actions)

    cache = belief.start(batch, kv_dtype=kv_dtype)
    prev = torch.zeros(batch, action_dim, device=device)
    step_mu = []
    sync(device)
    start = time.perf_counter()
    for t in range(context - 1):
        mu, _ = belief.step(cache, states[:, t], rho[:, t], resets[:, t], prev)
        step_mu.append(mu)
        prev = actions[:, t]
    sync(device)
    prefill_s = time.perf_counter() - start

    t = context - 1
    last = {}

    # each timed step runs on its own copy of the filled cache, made outside the timing
    copies = [copy.deepcopy(cache) for _ in range(repeats + 1)]

    def step_on_copy():
        last["out"] = belief.step(copies.pop(), states[:, t], rho[:, t], resets[:, t], prev)

    step_s = timed(step_on_copy, device, repeats)
    mu_last, std_last = last["out"]
    step_mu.append(mu_last)
    diff = max((torch.stack(step_mu, 1) - mu_full).abs().max().item(),
               (std_last - std_full[:, -1]).abs().max().item())
    return dict(batch=batch, infer_s=infer_s, step_s=step_s, prefill_s=prefill_s,
                ratio=infer_s / step_s, max_abs_diff=diff)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="craft", choices=["craft", "craft-sd", "gru",
                                                             "varibad"])
    parser.add_argument("--context", type=int, default=5000, help="tokens in the context")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--state-dim", type=int, default=39)
    parser.add_argument("--action-dim", type=int, default=4)
    parser.add_argument("--episode", type=int, default=500, help="frames per episode")
    parser.add_argument("--kv-dtype", nargs="+", default=["float32"],
                        choices=["float32", "bfloat16"], help="dtype of the step's cache")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's choice); small per-step ops "
                             "suffer badly from oversubscribed cores")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"{args.model}, context {args.context}, device {device}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'kv':>8} {'batch':>5} {'infer ms':>10} {'step ms':>9} {'ratio':>8} "
          f"{'prefill s':>10} {'max |diff|':>11}")
    for batch in args.batch:
        for kv in args.kv_dtype:
            r = bench(args.model, args.context, batch, device, args.repeats, args.state_dim,
                      args.action_dim, args.episode, getattr(torch, kv))
            print(f"{kv:>8} {r['batch']:>5} {r['infer_s'] * 1e3:>10.1f} "
                  f"{r['step_s'] * 1e3:>9.2f} {r['ratio']:>7.0f}x {r['prefill_s']:>10.1f} "
                  f"{r['max_abs_diff']:>11.2e}")


if __name__ == "__main__":
    main()
