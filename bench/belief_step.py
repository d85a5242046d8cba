"""Cost of one incremental CRAFT belief `step` against the memory floor of reading its cache.

    python bench/belief_step.py [--contexts 2 1000 2500 5000] [--batch 4] [--threads 1]
                                [--kv-dtype bfloat16 float32] [--kernel auto ops]
                                [--step-threads 1 2]
                                [--device cuda --step-graphs auto off]

On the CPU a step at a long context is bound by reading the keys and values its three
attentions cached. For each context length T and each `--kv-dtype` (the dtype of the cache,
`BeliefModel.start`) it times the step that adds token T to a cache holding T - 1 tokens, and,
in the same run, the floor: one `torch.bmm` that reads as many bytes as the step's attentions
read (all cached keys and values of the T tokens, laid out as the cache is; for a bfloat16
cache the faster of a bfloat16 and a float32 bmm of those bytes). It prints both,
their ratio, and the fixed part of the step (the step at T = 2, where almost nothing is read)
beside its own floor: one matmul (or matrix-vector product, the faster) that reads as many
bytes as the step's weights.

The timed caches are filled with random keys and values (the cost does not depend on them);
separately, a run of `--check-len` real steps is compared with a float32 `infer` of the same
frames, and its largest difference printed, so that every figure is of a step that computes the
right numbers. `--kernel auto ops` times the step as it runs (`CraftBelief.step_kernel`: on
a CPU one compiled kernel, `craft_model.fused_step`) and op by op in PyTorch (its attentions
`scaled_dot_product_attention`), in the same run; `--step-threads 1 2` times the compiled
kernel on each number of threads (`CraftBelief.step_threads`), each beside floors read by as
many torch threads (`--threads`: the op-by-op step's torch threads and its floors'). On a GPU,
`--step-graphs auto off` times the step replayed as CUDA graphs (one per bucket of positions)
and op by op. Default model sizes are the paper's (d 256, 1 block, 4 heads, FFN 512).
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

import torch

from craft_model import arrival_rewards, build_belief
from pipelines.rl.rollout import torch_threads


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_time(fn, device: torch.device, repeats: int, before=None) -> float:
    """Median wall time of fn() in seconds over `repeats` calls after two warm-up calls;
    before() (untimed) runs ahead of every call."""
    times = []
    for i in range(repeats + 2):
        if before is not None:
            before()
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        if i >= 2:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def frames(batch: int, context: int, state_dim: int, episode: int, device: torch.device):
    g = torch.Generator().manual_seed(0)
    states = (torch.randn(batch, context, state_dim, generator=g) * 0.05).cumsum(1)
    resets = torch.zeros(batch, context, dtype=torch.bool)
    resets[:, ::episode] = True
    rho = arrival_rewards(torch.rand(batch, context, generator=g), resets)
    return states.to(device), rho.to(device), resets.to(device)


def check(belief, batch: int, length: int, kv_dtype: torch.dtype, device: torch.device,
          state_dim: int, episode: int) -> float:
    """Largest |difference| of `length` steps' beliefs (mu and std) from a float32 infer."""
    states, rho, resets = frames(batch, length, state_dim, episode, device)
    with torch.inference_mode():
        mu, std = belief.infer(states, rho, resets)
    cache = belief.start(batch, kv_dtype=kv_dtype)
    diff = 0.0
    for t in range(length):
        mu_t, std_t = belief.step(cache, states[:, t], rho[:, t], resets[:, t])
        diff = max(diff, (mu_t - mu[:, t]).abs().max().item(),
                   (std_t - std[:, t]).abs().max().item())
    return diff


def filled_cache(belief, batch: int, tokens: int, kv_dtype: torch.dtype):
    """A cache whose rows hold `tokens` random keys and values."""
    cache = belief.start(batch, kv_dtype=kv_dtype)
    belief.reserve(cache, tokens + 1)
    g = torch.Generator().manual_seed(1)
    for buf in cache.buffers:
        buf.copy_(torch.randn(buf.shape, generator=g).to(buf.dtype))
    cache.lengths.fill_(tokens)
    return cache


def floor_seconds(cache, context: int, device: torch.device, repeats: int) -> tuple[float, int]:
    """Seconds of one bmm reading what a step at `context` reads, and those bytes: every
    buffer's first `context` slots as (rows, context, head_dim) matrices, each multiplied by
    a row vector (the pattern of attention's weights times values, the fastest of the bmm
    layouts that read them on a CPU). For a cache narrower than float32 the faster of that
    bmm and a float32 one reading the same bytes: a CPU without bf16 arithmetic (AVX2) runs a
    bf16 bmm below its memory's speed, and a floor must be the bytes' cost, not a kernel's."""
    rows, bytes_read, dtype, head = 0, 0, None, 0
    for buf in cache.buffers:
        n, hd = buf.shape[:-2].numel(), buf.shape[-1]  # rows of keys or values, head size
        rows += n
        bytes_read += n * context * hd * buf.element_size()
        dtype, head = buf.dtype, hd
    seconds = []
    for floor_dtype in dict.fromkeys([dtype, torch.float32]):
        slots = -(-bytes_read // (rows * head * floor_dtype.itemsize))  # the same bytes
        kv = torch.randn(rows, slots, head, device=device).to(floor_dtype)
        p = torch.randn(rows, 1, slots, device=device).to(floor_dtype)
        seconds.append(median_time(lambda p=p, kv=kv: torch.bmm(p, kv), device, repeats))
    return min(seconds), bytes_read


def weights_floor_seconds(belief, batch: int, device: torch.device,
                          repeats: int) -> tuple[float, int]:
    """Seconds to read as many float32 bytes as the step's weights (every parameter but the
    decoders', which a step does not use), and those bytes: the floor of the fixed part,
    which reads all of them once a step whatever the context. The faster of one matmul of
    `batch` rows and one matrix-vector product (which reads at the memory's speed where a
    CPU matmul of a few rows first packs its matrix) over weights of that size."""
    nbytes = sum(p.numel() * p.element_size() for name, p in belief.named_parameters()
                 if not name.split(".")[0].endswith("decoder"))
    width = belief.config.d_model
    weights = torch.randn(nbytes // (4 * width), width, device=device)
    rows, row = torch.randn(batch, width, device=device), torch.randn(width, device=device)
    return min(median_time(lambda: torch.mm(rows, weights.t()), device, repeats),
               median_time(lambda: torch.mv(weights, row), device, repeats)), nbytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--contexts", type=int, nargs="+", default=[2, 1000, 2500, 5000],
                        help="context lengths T: the timed step adds token T")
    parser.add_argument("--batch", type=int, nargs="+", default=[4])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--state-dim", type=int, default=39)
    parser.add_argument("--episode", type=int, default=500, help="frames per episode")
    parser.add_argument("--check-len", type=int, default=600,
                        help="steps compared with a float32 infer (0: no check)")
    parser.add_argument("--kv-dtype", nargs="+", default=["bfloat16", "float32"],
                        choices=["float32", "bfloat16"], help="dtype of the step's cache")
    parser.add_argument("--kernel", nargs="+", default=["auto", "ops"], choices=["auto", "ops"],
                        help="CraftBelief.step_kernel: on a CPU auto is the fused step")
    parser.add_argument("--step-graphs", nargs="+", default=["auto"], choices=["auto", "off"],
                        help="CraftBelief.step_graphs: on a GPU, auto replays CUDA graphs")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (0: torch's choice)")
    parser.add_argument("--step-threads", type=int, nargs="+", default=[1, 2],
                        help="CraftBelief.step_threads of the compiled CPU step")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    belief = build_belief("craft", args.state_dim, 4,
                          max_context_len=max(*args.contexts, 10_000)).to(device).eval()
    print(f"craft step, device {device}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    print(f"{'kernel':>6} {'graphs':>6} {'thr':>3} {'kv':>8} {'batch':>5} {'T':>6} "
          f"{'step ms':>8} {'floor ms':>9} {'MB read':>8} {'step/floor':>10}")
    results = {}
    fused = device.type == "cpu"  # where step_kernel "auto" is the compiled kernel
    runs = [(kernel, graphs, threads, batch, kv)
            for kernel, graphs in itertools.product(args.kernel, args.step_graphs)
            for threads in (args.step_threads if kernel == "auto" and fused else [None])
            for batch, kv in itertools.product(args.batch, args.kv_dtype)]
    default_threads = torch.get_num_threads()
    for kernel, graphs, threads, batch, kv in runs:
        belief.step_kernel, belief.step_graphs, belief.step_threads = kernel, graphs, threads
        tag = f"{kernel:>6} {graphs:>6} {threads or '-':>3} {kv:>8} {batch:>5}"
        dtype = getattr(torch, kv)
        for T in args.contexts:
            cache = filled_cache(belief, batch, T - 1, dtype)
            states, rho, resets = frames(batch, 1, args.state_dim, args.episode, device)
            resets.zero_()

            def step(cache=cache, states=states, rho=rho, resets=resets):
                belief.step(cache, states[:, 0], rho[:, 0], resets[:, 0])

            def rewind(cache=cache, T=T):
                cache.lengths.fill_(T - 1)

            step_s = median_time(step, device, args.repeats, rewind)
            with torch_threads(threads or default_threads):
                floor_s, nbytes = floor_seconds(cache, T, device, args.repeats)
            results[kernel, graphs, threads, batch, kv, T] = step_s
            print(f"{tag} {T:>6} {step_s * 1e3:>8.3f} {floor_s * 1e3:>9.3f} "
                  f"{nbytes / 1e6:>8.1f} {step_s / floor_s:>10.2f}")
        if 2 in args.contexts:
            fixed = results[kernel, graphs, threads, batch, kv, 2]
            with torch_threads(threads or default_threads):
                floor_s, nbytes = weights_floor_seconds(belief, batch, device, args.repeats)
            print(f"{tag}  fixed part (step at T = 2): "
                  f"{fixed * 1e3:.3f} ms; its floor, the step's {nbytes / 1e6:.1f} MB of "
                  f"weights read by one matmul or mv: {floor_s * 1e3:.3f} ms "
                  f"({fixed / floor_s:.2f}x)")
        if args.check_len:
            diff = check(belief, batch, args.check_len, dtype, device, args.state_dim,
                         args.episode)
            print(f"{tag}  {args.check_len} steps vs float32 "
                  f"infer: max |diff| {diff:.2e}")


if __name__ == "__main__":
    main()
