"""Pretraining throughput, memory and data loading, measured in one run.

1. Training tokens/s of the full ``craft`` step (window sampling, tensors, ELBO, Adam) against
   a bare stack of three attention blocks of the same sizes (causal self-attention, causal
   self-attention, causal cross-attention; d 256, 4 heads, FFN 512, SDPA) doing forward,
   backward and Adam on random inputs. Goal: craft >= 0.8 x the bare stack.
2. Peak memory of one craft training step at context 5,000 and batch 10 (a fresh process, its
   peak RSS; on CUDA, the allocator's peak). Goal: under 8 GB.
3. Loading a dataset into training arrays (``load_contexts``): pass ``--dataset`` (repeat it with
   ``--repeat`` to reach a full ML-10 collection's 3.75 M frames). Goal: under 10 s.

    .venv/bin/python bench/pretrain_throughput.py --dataset runs/ml10-success --repeat 5
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from craft_data.contexts import ContextData, load_contexts, sample_windows
from pipelines.training import elbo_step, resolve_device, to_tensors

D, HEADS, FFN = 256, 4, 512


class BareBlock(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(D), nn.LayerNorm(D)
        self.q, self.k, self.v, self.o = (nn.Linear(D, D) for _ in range(4))
        self.ffn = nn.Sequential(nn.Linear(D, FFN), nn.GELU(), nn.Linear(FFN, D))

    def forward(self, x: torch.Tensor, kv: torch.Tensor | None = None) -> torch.Tensor:
        B, T, _ = x.shape
        h = self.ln1(x)
        src = h if kv is None else kv

        def heads(t):
            return t.view(B, T, HEADS, D // HEADS).transpose(1, 2)

        y = F.scaled_dot_product_attention(heads(self.q(h)), heads(self.k(src)),
                                           heads(self.v(src)), is_causal=True)
        x = x + self.o(y.transpose(1, 2).reshape(B, T, D))
        return x + self.ffn(self.ln2(x))


class BareStack(nn.Module):
    """The attention work of CRAFT and nothing else."""

    def __init__(self) -> None:
        super().__init__()
        self.states, self.rewards, self.cross = BareBlock(), BareBlock(), BareBlock()

    def forward(self, s: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        u_s, u_r = self.states(s), self.rewards(r)
        return self.cross(u_s, kv=u_r)


def synthetic_contexts(n_contexts: int, length: int, episodes: int) -> ContextData:
    rng = np.random.default_rng(0)
    n = n_contexts * length
    resets = np.zeros(n, bool)
    resets[::length // episodes] = True
    return ContextData(
        states=rng.standard_normal((n, 39)).astype(np.float32),
        next_rewards=rng.random(n).astype(np.float32), resets=resets,
        episode_last=np.roll(resets, -1),
        context_starts=np.arange(0, n, length), context_lengths=np.full(n_contexts, length),
        context_tasks=["t"] * n_contexts, context_groups=np.arange(n_contexts))


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_steps(step, steps: int, device: torch.device, warmup: int = 2) -> float:
    """Seconds per step; on CUDA the queued kernels are waited for before the clock stops."""
    for _ in range(warmup):
        step()
    sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        step()
    sync(device)
    return (time.perf_counter() - start) / steps


def throughput(args, device: torch.device) -> tuple[float, float]:
    from craft_model import build_belief

    data = synthetic_contexts(40, args.context, 2)
    belief = build_belief("craft", state_dim=39).to(device)
    optimizer = torch.optim.Adam(belief.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    contexts = np.arange(data.num_contexts)

    def craft_step():
        window = sample_windows(data, contexts, args.batch, args.context, rng)
        elbo_step(belief, optimizer, to_tensors(window, device), device)

    bare = BareStack().to(device)
    bare_opt = torch.optim.Adam(bare.parameters(), lr=1e-3)
    s = torch.randn(args.batch, args.context, D, device=device)
    r = torch.randn(args.batch, args.context, D, device=device)

    def bare_step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            loss = bare(s, r).float().pow(2).mean()
        bare_opt.zero_grad(set_to_none=True)
        loss.backward()
        bare_opt.step()

    tokens = args.batch * args.context
    # interleave the two so that machine noise hits both alike
    craft_t, bare_t = [], []
    for _ in range(args.rounds):
        craft_t.append(time_steps(craft_step, args.steps, device))
        bare_t.append(time_steps(bare_step, args.steps, device))
    return tokens / float(np.median(craft_t)), tokens / float(np.median(bare_t))


def peak_memory(device: torch.device, context: int, batch: int) -> float:
    """GB at the peak of one craft training step (RSS of this fresh process on the CPU)."""
    from craft_model import build_belief

    data = synthetic_contexts(batch, context, 10)
    belief = build_belief("craft", state_dim=39).to(device)
    optimizer = torch.optim.Adam(belief.parameters(), lr=1e-3)
    window = sample_windows(data, np.arange(batch), batch, context, np.random.default_rng(0))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    elbo_step(belief, optimizer, to_tensors(window, device), device)
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated() / 1e9
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, before / 1e6


def print_peak_memory(device: str) -> None:
    out = subprocess.run([sys.executable, __file__, "--memory-only", "--device", device],
                         capture_output=True, text=True, check=True)
    peak = json.loads(out.stdout)
    if isinstance(peak, list):
        print(f"peak RSS of a training step at context 5,000, batch 10: {peak[0]:.2f} GB "
              f"(process before the step: {peak[1]:.2f} GB)  (goal < 8 GB)")
    else:
        print(f"peak CUDA memory of a training step at context 5,000, batch 10: {peak:.2f} GB "
              "(goal < 8 GB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--context", type=int, default=500, help="tokens per window (speed)")
    parser.add_argument("--batch", type=int, default=10)
    parser.add_argument("--steps", type=int, default=5, help="timed steps per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--dataset", help="a LeRobot dataset to time loading on")
    parser.add_argument("--repeat", type=int, default=1, help="read --dataset this many times")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory step")
    parser.add_argument("--memory-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    device = resolve_device(args.device)

    if args.memory_only:
        print(json.dumps(peak_memory(device, 5000, 10)))
        return

    craft_tps, bare_tps = throughput(args, device)
    print(f"device {device}, batch {args.batch}, context {args.context}, "
          f"torch threads {torch.get_num_threads()}")
    print(f"bare 3-block stack (fwd+bwd+Adam): {bare_tps:9,.0f} tokens/s")
    print(f"craft full training step:          {craft_tps:9,.0f} tokens/s")
    print(f"ratio craft / bare: {craft_tps / bare_tps:.2f}  (goal >= 0.80)")

    if not args.no_memory:
        print_peak_memory(args.device)

    if args.dataset:
        start = time.perf_counter()
        data = load_contexts([args.dataset] * args.repeat)
        seconds = time.perf_counter() - start
        print(f"load_contexts: {len(data.states):,} frames ({args.repeat} x {args.dataset}) "
              f"into training arrays in {seconds:.1f} s (goal < 10 s for 3.75 M frames)")


if __name__ == "__main__":
    main()
