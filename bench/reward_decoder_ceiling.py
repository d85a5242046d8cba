"""How precisely the belief's reward decoder predicts a reward when it is given the task: the
decoder's own ceiling, beside copying the last reward.

The noise-0 bar of docs/belief_recipe.md asks a belief's decoded reward (``reward_r2``) to beat
copying the last reward seen (``reward_r2_copy``) at every position inside an episode. This
trains the reward decoder every belief model uses (``craft_model.RewardDecoder``, f_r(s_j,
s_{j+1}, b) with the recipe's ``reward_decoder_next_state``) with the hidden goal in place of
the belief b, on every transition of the training collections and of their relabelled views
(``craft collect --relabel K``), normalised and on the reward scale as ``craft pretrain``
does. It then reads it, as ``craft probe`` reads a belief's decoder, at the recipe sweep's
positions of a probe set's contexts: R^2 and RMSE in reward units, beside the copy's. Two
inputs in place of b:

- ``goal``: the goal alone, what a belief that knows the task exactly gives;
- ``goal+copy``: the goal and the last reward seen (the copy's own prediction), what a belief
  that also carries the last reward gives;
- ``none``: no task at all (a constant in place of b), what the states alone give the
  decoder: beside ``goal`` it says how much of a decoder's lead over the copy needs the task.

``--head bounded`` squashes the decoder's output into the training rewards' range (the belief
models' decoder is linear there): a reward that rests at its maximum is then met by a
saturated sigmoid rather than by fitting a constant. ``--head residual`` adds the decoder's
output to the copy (both on the decoder's scale): it predicts the reward's change over the
transition, which is 0 wherever the reward rests.

No belief is trained: where the ``goal`` decoder does not beat the copy, knowing the task is
not enough for this decoder to beat it; what stops it is its precision as a fit.

    python bench/reward_decoder_ceiling.py --train runs/ml1/train-scripted-k4 \\
      runs/ml1/train-random-k4 --probe runs/ml1/test-noise0 --horizon 150
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from belief_recipe import probe_positions  # the same positions as the recipe sweep's

from craft_data.contexts import ContextData, Normalization, load_contexts
from craft_data.features import RELABEL_COLUMNS
from craft_data.frames import read_info
from craft_data.hub import resolve_dataset
from craft_model import build_belief, scale_rewards
from pipelines.probe import last_seen_reward
from pipelines.probe_fit import r2_score

INPUTS = ("goal", "goal+copy", "none")
HEADS = ("linear", "bounded", "residual")
# the size of what each input puts where the decoder reads b
TASK_DIM = {"goal": 3, "goal+copy": 4, "none": 1}


def transitions(data: ContextData, rewards: np.ndarray, goals: np.ndarray
                ) -> dict[str, np.ndarray]:
    """Every transition j -> j+1 inside an episode with a finite reward: the frame j, its
    position in its context (output p = j + 1 - start decodes it), its reward ``rewards[j]``
    under ``goals[j]`` and the last reward the belief had seen when it was earned (the copy:
    output p's newest arrival reward, never another context's)."""
    view = replace(data, next_rewards=rewards)
    frames = np.flatnonzero(~data.episode_last & np.isfinite(rewards))
    starts = data.context_starts[np.searchsorted(data.context_starts, frames, side="right") - 1]
    copy, source = last_seen_reward(view, frames + 1, lag=1)
    own = (source >= starts) & np.isfinite(copy)
    frames, starts, copy = frames[own], starts[own], copy[own]
    return {"frame": frames, "position": frames + 1 - starts, "reward": rewards[frames],
            "goal": goals[frames], "copy": copy}


def training_set(data: ContextData) -> dict[str, np.ndarray]:
    """The real transitions and those of every relabelled view, concatenated."""
    parts = [transitions(data, data.next_rewards, data.goals)]
    if data.relabel_rewards is not None:
        for k in range(data.relabel_rewards.shape[1]):
            parts.append(transitions(data, data.relabel_rewards[:, k], data.relabel_goals[:, k]))
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


class GoalDecoder(torch.nn.Module):
    """The reward decoder of a belief model built as the goal recipe decodes (f_r(s_j, s_{j+1},
    b)), normalising and scaling states and rewards as that model does, with the normalised
    goal (and, for ``goal+copy``, the last reward on the decoder's scale; for ``none``, a
    constant 0) where it reads b. With ``bounds`` (the training targets' least and greatest)
    its output is squashed into them by a sigmoid, so that a reward that rests at its maximum
    can be met without a fit to a constant; with ``residual`` it is added to the copy's."""

    def __init__(self, state_dim: int, inputs: str, reward_scale: str, norm: Normalization,
                 residual: bool = False):
        super().__init__()
        # only its reward decoder and its normalisation are used: every belief model's are these
        self.model = build_belief(
            "gru", state_dim=state_dim, latent_dim=TASK_DIM[inputs],
            reward_scale=reward_scale, reward_decoder_next_state=True,
            state_mean=norm.state_mean, state_std=norm.state_std,
            reward_mean=norm.reward_mean, reward_std=norm.reward_std)
        self.decoder = self.model.reward_decoder
        self.goal_mean, self.goal_std = norm.goal_mean, norm.goal_std
        self.inputs = inputs
        self.residual = residual
        self.bounds: tuple[float, float] | None = None

    def features(self, data: ContextData, rows: dict[str, np.ndarray]
                 ) -> tuple[torch.Tensor, ...]:
        """The decoder's inputs (s_j, s_{j+1}, task, the copy on the decoder's scale) of
        ``rows``, normalised, and its target."""
        def tensor(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(a, np.float32))

        with torch.no_grad():
            states = self.model.normalize_states(tensor(data.states))
            copy = self.model.reward_target(tensor(rows["copy"]))
            if self.inputs == "none":
                task = torch.zeros(len(copy), 1)
            else:
                task = tensor((rows["goal"] - self.goal_mean) / self.goal_std)
            if self.inputs == "goal+copy":
                last = self.model.normalize_rewards(tensor(rows["copy"]))[:, None]
                task = torch.cat([task, last], 1)
            return (states[rows["frame"]], states[rows["frame"] + 1], task, copy,
                    self.model.reward_target(tensor(rows["reward"])))

    def forward(self, state: torch.Tensor, next_state: torch.Tensor, task: torch.Tensor,
                copy: torch.Tensor) -> torch.Tensor:
        out = self.decoder(task, state, next_state, None)  # (N,)
        if self.residual:
            return copy + out
        if self.bounds is None:
            return out
        low, high = self.bounds
        return low + (high - low) * torch.sigmoid(out)


def fit(decoder: GoalDecoder, inputs: tuple[torch.Tensor, ...], steps: int, batch: int,
        lr: float, seed: int) -> float:
    """Adam on the mean squared error of normalised rewards, as the ELBO's reward term;
    returns the last 100 updates' mean loss."""
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(decoder.decoder.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        pick = torch.randint(len(inputs[0]), (batch,), generator=generator)
        *features, target = (x[pick] for x in inputs)
        loss = (decoder(*features) - target).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return float(np.mean(losses[-100:]))


def probe(decoder: GoalDecoder, data: ContextData,
          positions: list[int]) -> dict[str, dict[int, float | None]]:
    """R^2 and RMSE (reward units) of the decoder and of the copy at each position p: the
    target r_p of the transition p-1 -> p inside an episode, as ``craft probe`` reads it."""
    rows = transitions(data, data.next_rewards, data.goals)
    out: dict[str, dict[int, float | None]] = {m: {} for m in (
        "reward_r2", "reward_r2_copy", "reward_rmse", "reward_rmse_copy")}
    with torch.no_grad():
        *features, _ = decoder.features(data, rows)
        pred = decoder.model.reward_from_target(decoder(*features)).double().numpy()
    for p in positions:
        here = rows["position"] == p
        if not here.any():  # p = H: a reset, no transition inside an episode
            for values in out.values():
                values[p] = None
            continue
        target, copy = rows["reward"][here].astype(np.float64), rows["copy"][here]
        out["reward_r2"][p], out["reward_r2_copy"][p] = (r2_score(target, pred[here]),
                                                         r2_score(target, copy))
        out["reward_rmse"][p] = float(np.sqrt(np.mean((target - pred[here]) ** 2)))
        out["reward_rmse_copy"][p] = float(np.sqrt(np.mean((target - copy) ** 2)))
    return out


def fmt(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.3g}" if abs(value) >= 1e3 or abs(value) < 1e-2 else f"{value:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", type=Path, nargs="+", required=True,
                        help="pretraining collections (with observation.goal; relabelled ones "
                        "add their views)")
    parser.add_argument("--probe", type=Path, nargs="+", required=True, help="probe sets")
    parser.add_argument("--horizon", type=int, required=True, help="H, steps per episode")
    parser.add_argument("--inputs", default=",".join(INPUTS), help=f"of {', '.join(INPUTS)}")
    parser.add_argument("--reward-scale", default="symlog", choices=["linear", "symlog"])
    parser.add_argument("--head", default="linear", choices=HEADS,
                        help="the decoder's output as the belief models have it (linear), "
                        "squashed into the training rewards' range by a sigmoid (bounded), or "
                        "added to the copy (residual)")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--batch-size", type=int, default=1024, help="transitions per update")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="write the figures and config here as JSON")
    args = parser.parse_args()
    chosen = args.inputs.split(",")
    if unknown := sorted(set(chosen) - set(INPUTS)):
        parser.error(f"unknown --inputs {unknown}; choose from {', '.join(INPUTS)}")
    positions = probe_positions(args.horizon)
    relabelled = all(k in read_info(resolve_dataset(d))["features"]
                     for d in args.train for k in RELABEL_COLUMNS)
    train = load_contexts(args.train, with_goals=True, with_relabels=relabelled)
    if train.goals is None or not np.isfinite(train.goals).all():
        parser.error("every --train collection needs observation.goal on every frame")
    norm = Normalization.of(train, np.arange(train.num_contexts), reward_transform=lambda r:
                            scale_rewards(torch.from_numpy(r), args.reward_scale).numpy())
    rows = training_set(train)
    print(f"{len(rows['frame'])} training transitions ({train.num_contexts} contexts and "
          f"their relabelled views), reward scale {args.reward_scale}")
    result: dict = {"config": {k: (str(v) if isinstance(v, Path) else v)
                               for k, v in vars(args).items()}, "figures": {}}
    result["config"]["train"] = [str(d) for d in args.train]
    result["config"]["probe"] = [str(d) for d in args.probe]
    probe_sets = {str(d): load_contexts([d], with_goals=True) for d in args.probe}
    for inputs in chosen:
        tick = time.perf_counter()
        torch.manual_seed(args.seed)  # each input's decoder starts alike, whatever ran before
        decoder = GoalDecoder(train.state_dim, inputs, args.reward_scale, norm,
                              residual=args.head == "residual")
        inputs_and_target = decoder.features(train, rows)
        if args.head == "bounded":
            target = inputs_and_target[-1]
            decoder.bounds = (float(target.min()), float(target.max()))
        loss = fit(decoder, inputs_and_target, args.steps, args.batch_size, args.lr, args.seed)
        print(f"\n{inputs}, {args.head} head: {args.steps} updates in "
              f"{time.perf_counter() - tick:.0f} s, final loss {loss:.4g} (normalised)")
        for dataset, data in probe_sets.items():
            figures = probe(decoder, data, positions)
            result["figures"].setdefault(inputs, {})[dataset] = figures
            shown = [p for p in positions if figures["reward_rmse"][p] is not None]
            print(f"  {dataset}")
            print("    " + "position".ljust(18) + "".join(f"{p:>10d}" for p in shown))
            for metric, values in figures.items():
                print("    " + metric.ljust(18) + "".join(f"{fmt(values[p]):>10}" for p in shown))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
