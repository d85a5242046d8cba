"""A diagnosis, not a recipe: pretrain on some collections with the states' and the reward's
normalisation statistics of others, to see whether the statistics are what a mix of data does
to a belief.

`craft pretrain` normalises every input and target with one set of statistics, those of all
its training frames. Beside scripted meta-episodes (rewards near 10) a random arm's rewards
(near 1) are a narrow band in those units. This script runs `craft pretrain`'s own code on
``--train`` with the statistics (state mean and std, reward mean and std) of ``--stats``
instead; everything else, the goal's statistics included, is the training data's. The belief
stores the statistics it was trained with, so ``craft probe RUN DATASET`` scores it as it
learnt.

    python bench/normalisation_swap.py --train runs/ml1/train-random-k4 \\
      --stats runs/ml1/train-scripted-k4 runs/ml1/train-random-k4 \\
      --out runs/ml1/k4-random-only-mix-stats --steps 1500 --batch-size 8 --seed 0 \\
      --model latent_dim=5 --model reward_scale=linear
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

import pipelines.pretrain as pretraining
from cli.main import parse_overrides
from craft_data.contexts import Normalization, load_contexts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", nargs="+", required=True, help="the collections to train on")
    parser.add_argument("--stats", nargs="+", required=True,
                        help="the collections whose statistics the belief normalises with")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", action="append", default=[], help="KEY=VALUE, as craft's")
    args = parser.parse_args()

    model = parse_overrides(args.model)
    config = pretraining.PretrainConfig(
        datasets=args.train, out=args.out, steps=args.steps, batch_size=args.batch_size,
        seed=args.seed, checkpoint_every=args.steps, model=model, device="cpu",
        show_progress=False)
    stats_data = load_contexts(args.stats)
    # the other collections' rewards on the scale the model reads them on, as its own are
    stats = Normalization.of(stats_data, np.arange(stats_data.num_contexts),
                             reward_transform=pretraining.reward_transform(config))
    prepare = pretraining.prepare_data
    own = {}  # the training data's own statistics, for the record

    def prepare_with_stats(config):
        prepared = prepare(config)
        own["reward_std"] = prepared.norm.reward_std
        prepared.norm = dataclasses.replace(
            prepared.norm, state_mean=stats.state_mean, state_std=stats.state_std,
            reward_mean=stats.reward_mean, reward_std=stats.reward_std)
        return prepared

    pretraining.prepare_data = prepare_with_stats  # _pretrain looks it up at call time
    run = pretraining.pretrain(config)
    (run / "stats_from.json").write_text(json.dumps({
        "stats": args.stats, "reward_mean": stats.reward_mean, "reward_std": stats.reward_std,
        "own_reward_std": own["reward_std"]}, indent=1))
    print(f"run in {run} (the statistics of {', '.join(args.stats)})")


if __name__ == "__main__":
    main()
