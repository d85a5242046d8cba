"""Where CRAFT's cross-attention looks: per head, the share of its weight on each earlier
episode, on the last 20 tokens, its entropy and its top slots, at chosen query positions.

    python bench/craft_attention.py RUN DATASET [--contexts 3] [--positions 100 200 400]

RUN is a CRAFT run or checkpoint, DATASET a collection with the same state layout (for a
held-out check: one of test variations). The belief for acting at s_p is the first cross
block's attention of query u^s_p over keys at slots 0..p-1; a head that keeps looking at the
same few slots of episode 1 wherever the query is gives the same reward features at every
position, which is what a flat goal probe of mu_p (``craft probe``'s ``goal_r2``) looks like
from the inside.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from craft_data.contexts import load_contexts
from craft_data.features import OBS_STATE, REWARD
from craft_model import arrival_rewards, load_belief


def cross_weights(belief, states: torch.Tensor, rho: torch.Tensor,
                  resets: torch.Tensor) -> torch.Tensor:
    """(H, T-1, T-1) softmax weights of the first cross block for one context: row i is the
    query at position i + 1, column j the key at slot j (causal: j <= i)."""
    captured = {}
    attn = belief.cross_blocks[0].attn
    attend = attn.attend

    def capture(q, k, v, mask=None, is_causal=False):
        scores = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5  # (1, H, T-1, T-1)
        causal = torch.ones(scores.shape[-2:], dtype=torch.bool).tril()
        captured["w"] = scores.masked_fill(~causal, float("-inf")).softmax(-1)[0]
        return attend(q, k, v, mask, is_causal)

    attn.attend = capture
    try:
        with torch.no_grad():
            belief.infer(states, rho, resets)
    finally:
        del attn.attend  # back to the class's method
    return captured["w"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run")
    parser.add_argument("dataset")
    parser.add_argument("--contexts", type=int, default=3)
    parser.add_argument("--positions", type=int, nargs="+", default=[100, 200, 400])
    args = parser.parse_args()
    torch.set_num_threads(1)
    belief = load_belief(args.run).eval()
    if not hasattr(belief, "cross_blocks"):
        raise SystemExit(f"{args.run} holds a {belief.model_type} model, not CRAFT")
    data = load_contexts([args.dataset], OBS_STATE, REWARD, with_actions=False)
    for c in range(min(args.contexts, data.num_contexts)):
        start, n = int(data.context_starts[c]), int(data.context_lengths[c])
        frames = slice(start, start + n)
        resets = torch.as_tensor(data.resets[frames])[None]
        rho = arrival_rewards(torch.as_tensor(data.next_rewards[frames]).float()[None], resets)
        w = cross_weights(belief, torch.as_tensor(data.states[frames]).float()[None], rho,
                          resets)
        episode_starts = np.flatnonzero(data.resets[frames])
        print(f"context {c} ({data.context_tasks[c]}, {n} frames, episodes start at "
              f"{episode_starts.tolist()})")
        for p in args.positions:
            if not 1 <= p < n:
                continue
            row = w[:, p - 1, :p]  # (H, p): query u^s_p over slots 0..p-1
            episode_of = np.searchsorted(episode_starts, np.arange(p), side="right") - 1
            for h in range(row.shape[0]):
                shares = [float(row[h, episode_of == e].sum())
                          for e in range(episode_of.max() + 1)]
                entropy = float(-(row[h].clamp_min(1e-12).log() * row[h]).sum())
                print(f"  p {p:5d} head {h}: per episode "
                      f"{' '.join(f'{s:.2f}' for s in shares)}, last 20 "
                      f"{float(row[h, -20:].sum()):.2f}, entropy {entropy:.1f} nats, top slots "
                      f"{row[h].topk(min(5, p)).indices.tolist()}")


if __name__ == "__main__":
    main()
