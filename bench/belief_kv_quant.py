"""Would an int8 key/value cache pay for the CRAFT step on a CPU? Its accuracy and its speed.

    python bench/belief_kv_quant.py [--train-steps 300] [--context 5000]

Accuracy, on a trained model: a small CRAFT (d 64, 2 heads) is trained with the ELBO on
synthetic meta-episodes whose rewards reveal a hidden goal (so that its attention has learnt
something to attend to), then stepped through held-out meta-episodes with the cache in float32,
in bfloat16 and in int8, each compared with a float32 `infer`. int8 is symmetric, one scale per
token, head and key-or-value (absmax / 127), as a quantised cache would store it; it is
emulated exactly by rounding each newly written slot of a float32 cache in place (the
attention then reads what an int8 cache dequantised in float32 would give).

Speed, at the paper's sizes: what the step's attentions read at `--context` tokens, bf16 SDPA
and the step's own fused CPU kernel (`craft_model.cached_attention`, which reads bf16) against
the int8 alternatives that eager PyTorch offers on a CPU (it has no attention kernel that reads
int8): dequantising the slice to bf16 and running SDPA, or scores and weighted sum
as matmuls in float32 after dequantising. Each is timed on the same data, one thread.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

from craft_model import arrival_rewards, build_belief
from craft_model.cached_attention import CachedAttention


def synthetic(batch: int, T: int, episode: int, g: torch.Generator):
    """Meta-episodes of `T // episode` episodes on one hidden goal per row: the state is a
    random walk of a 3-d hand (plus 6 noise dims), the reward -|hand - goal|."""
    goal = torch.rand(batch, 1, 3, generator=g) * 2 - 1
    steps = torch.randn(batch, T, 3, generator=g) * 0.1
    resets = torch.zeros(batch, T, dtype=torch.bool)
    resets[:, ::episode] = True
    hand = torch.zeros(batch, T, 3)
    for t in range(T):
        hand[:, t] = (0 if resets[0, t] else hand[:, t - 1]) + steps[:, t]
    states = torch.cat([hand, torch.randn(batch, T, 6, generator=g) * 0.1], -1)
    next_rewards = -(hand - goal).norm(dim=-1)
    return states, next_rewards, resets


def train(steps: int, T: int, episode: int, seed: int):
    torch.manual_seed(seed)
    belief = build_belief("craft", 9, 1, d_model=64, n_heads=2, ffn_dim=128, state_embed_dim=16,
                          reward_embed_dim=8, reward_decoder_layers=(64, 64))
    g = torch.Generator().manual_seed(seed)
    states, next_rewards, resets = synthetic(256, T, episode, g)
    belief.set_normalization(states.flatten(0, 1).mean(0), states.flatten(0, 1).std(0),
                             next_rewards.mean(), next_rewards.std())
    opt = torch.optim.Adam(belief.parameters(), lr=1e-3)
    first = last = None
    for _ in range(steps):
        rows = torch.randint(0, 256, (16,), generator=g)
        loss = belief.elbo(dict(states=states[rows], next_rewards=next_rewards[rows],
                                resets=resets[rows]))
        opt.zero_grad()
        loss["loss"].backward()
        opt.step()
        mse = loss["reward_mse"].item()
        first = mse if first is None else first
        last = mse if last is None else 0.9 * last + 0.1 * mse
    return belief.eval(), first, last


def quantise_slot_(cache, slot: int) -> None:
    """Round slot `slot` of every buffer to int8 with one scale per (token, head, k or v)."""
    for buf in cache.buffers:
        x = buf[..., slot, :]
        scale = x.abs().amax(-1, keepdim=True).clamp(min=1e-12) / 127
        x.copy_((x / scale).round().clamp(-127, 127) * scale)


def max_diff(belief, states, rho, resets, mode: str) -> float:
    with torch.inference_mode():
        mu, std = belief.infer(states, rho, resets)
    B, T, _ = states.shape
    cache = belief.start(B, kv_dtype=torch.bfloat16 if mode == "bfloat16" else torch.float32)
    diff = 0.0
    for t in range(T):
        mu_t, std_t = belief.step(cache, states[:, t], rho[:, t], resets[:, t])
        if mode == "int8":
            quantise_slot_(cache, t)
        diff = max(diff, (mu_t - mu[:, t]).abs().max().item(),
                   (std_t - std[:, t]).abs().max().item())
    return diff


def median_ms(fn, repeats: int = 20) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def speed(context: int) -> None:
    rows, hd = 3 * 4 * 4, 64  # three attentions x batch 4 x 4 heads, the paper's head size
    g = torch.Generator().manual_seed(0)
    k = torch.randn(rows, context, hd, generator=g)
    v = torch.randn(rows, context, hd, generator=g)
    q = torch.randn(rows, 1, hd, generator=g)
    kb, vb, qb = k.bfloat16(), v.bfloat16(), q.bfloat16()
    ks = k.abs().amax(-1, keepdim=True) / 127
    vs = v.abs().amax(-1, keepdim=True) / 127
    k8, v8 = (k / ks).round().to(torch.int8), (v / vs).round().to(torch.int8)
    ksb, vsb = ks.bfloat16(), vs.bfloat16()

    def sdpa_bf16():
        F.scaled_dot_product_attention(qb[:, None], kb[:, None], vb[:, None])

    fused = CachedAttention(torch.stack([kb, vb], 1)[:, None].contiguous())  # (rows, 1, 2, T, hd)

    def fused_bf16():
        fused(q, context)

    def dequant_sdpa():
        F.scaled_dot_product_attention(qb[:, None], (k8.to(torch.bfloat16) * ksb)[:, None],
                                       (v8.to(torch.bfloat16) * vsb)[:, None])

    def int8_matmuls():
        # scores from int8 keys with their scales applied after the dot product
        s = torch.bmm(k8.float(), q.transpose(1, 2)).squeeze(-1) * ks.squeeze(-1) / hd ** 0.5
        p = torch.softmax(s, -1)[:, None] * vs.squeeze(-1)[:, None]
        torch.bmm(p, v8.float())

    mb = {"bf16": 2 * kb.nbytes / 1e6, "int8": (2 * k8.nbytes + 4 * ks.numel()) / 1e6}
    print(f"attention reads at context {context} (batch 4, 3 attentions, one thread):")
    print(f"  bf16 cache, SDPA                    {median_ms(sdpa_bf16):8.2f} ms  "
          f"({mb['bf16']:.1f} MB)")
    print(f"  bf16 cache, the step's fused kernel {median_ms(fused_bf16):8.2f} ms  "
          f"({mb['bf16']:.1f} MB; craft_model.cached_attention)")
    print(f"  int8 cache, dequantise to bf16+SDPA {median_ms(dequant_sdpa):8.2f} ms  "
          f"({mb['int8']:.1f} MB)")
    print(f"  int8 cache, float32 matmuls         {median_ms(int8_matmuls):8.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-steps", type=int, default=300)
    parser.add_argument("--train-len", type=int, default=200, help="training context length")
    parser.add_argument("--eval-len", type=int, default=1000, help="stepped context length")
    parser.add_argument("--episode", type=int, default=100, help="frames per episode")
    parser.add_argument("--context", type=int, default=5000, help="context of the speed test")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    belief, first, last = train(args.train_steps, args.train_len, args.episode, args.seed)
    print(f"trained {args.train_steps} steps: reward MSE {first:.3f} -> {last:.3f} "
          "(normalised; the belief explains the rewards when this falls well below 1)")
    g = torch.Generator().manual_seed(args.seed + 1)
    states, next_rewards, resets = synthetic(4, args.eval_len, args.episode, g)
    rho = arrival_rewards(next_rewards, resets)
    for mode in ("float32", "bfloat16", "int8"):
        diff = max_diff(belief, states, rho, resets, mode)
        print(f"  {mode:>8} cache: {args.eval_len} steps, max |belief - float32 infer| "
              f"{diff:.2e}")
    speed(args.context)


if __name__ == "__main__":
    main()
