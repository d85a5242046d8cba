"""``craft probe``: what a belief model's latent holds about the task, along each context.

At each probe position p (output p of a context: the belief for acting at s_p, which has seen
s_0..s_p and the arrival rewards of s_0..s_{p-1}, see ``docs/alignment.md``) and over the
contexts longer than p:

- ``accuracy``: a multinomial logistic regression (small L2) from the latent mean mu_p to the
  task name; ``accuracy_state``: the same probe from the state s_p alone, the trivial answer
  beside it (a door's or a drawer's state shows the task);
- ``goal_r2``: a ridge regression from mu_p to the hidden goal ``observation.goal`` (its
  penalty chosen by cross-validation inside each fit side, see
  ``pipelines.probe_fit.RIDGE_L2``); R^2 = 1 - SSE / SST per goal coordinate, averaged over
  the coordinates that vary (a constant coordinate, SST 0, is left out rather than giving
  NaN; None if none varies);
- ``goal_r2_state``: the same ridge probe from the state s_p alone, and ``goal_r2_joint`` from
  s_p and mu_p together; ``goal_gain`` = joint - state is what the belief knows of the goal
  that the state does not show. Scripted trajectories go straight to their goal, so a state in
  mid-episode often shows it; at the first frame of a later episode (p = H, the initial state
  again) it shows nothing, and whatever the joint probe finds came through the belief;
- ``accuracy_mean``, ``goal_r2_mean``: the same probes on the running mean of mu_1..mu_p (output
  0 is the prior N(0, I), the same for every context, so it is left out of the mean), and
  ``accuracy_state_mean``, ``goal_r2_state_mean``, ``goal_r2_joint_mean``, ``goal_gain_mean``:
  the state side of those is [s_p, mean of s_0..s_p], the states' history as the running
  latent sees it;
- ``reward_r2``: R^2 of the model's own reward decoder at output p, fed the latent mean (not a
  sample, so the score is deterministic) and decoding transition p-1 -> p, i.e. r_p =
  ``next_rewards[p-1]``, as the ELBO does. R^2 is invariant to the affine reward normalisation,
  so it is the same on the raw and the normalised scale. Contexts whose frame p-1 ends an
  episode have no transition there and are left out. No fitting is involved: the decoder was
  trained, maybe on these very contexts;
- ``reward_r2_copy``: R^2 of predicting that same target by the last reward the belief has
  seen (the newest arrival reward before s_p that is not a reset; at s_p for VariBAD, whose
  output p has seen r_p), no fit, over the contexts that have both. Rewards are smooth, so
  this copy is a strong predictor: ``reward_r2`` is evidence of task inference only where it
  beats it;
- ``reward_rmse`` and ``reward_rmse_copy``: the root-mean-square errors of the same two
  predictions, in the reward's own units. An R^2 divides by how much r_p varies across the
  contexts, and where it barely varies (a scripted arm resting at its goal, every context
  earning the same reward) a small error is a large negative R^2: the errors show whether
  the decoder is far off or the target nearly constant;
- ``goal_r2_decoded`` and ``goal_error_decoded``, for a belief pretrained with goal supervision
  (``craft pretrain --goal-weight``, a goal decoder): R^2 of the goal its own decoder reads
  from mu_p, and that goal's root-mean-square error per coordinate in the goal's units
  (metres in MetaWorld). No fitting is involved, as for ``reward_r2``: the decoder was trained
  on the pretraining variations, and on held-out ones this is the belief's goal estimate as a
  policy could read it. None for a model without a goal decoder;
- ``active_dims``: the latent dimensions whose KL(N(mu_p, std_p) || N(0, 1)), averaged over
  the probed contexts, exceeds 0.05 nats: the dimensions that carry anything;
- ``goal_r2_ideal`` and ``goal_blind``, on data collected with ``craft collect --relabel K``
  (which records, at every step, the reward the same states would have earned under K other
  variations' goals): the ceiling on what the rewards say of the goal. An ideal reader of the
  rewards, which knows the reward function and the candidate goals (the context's own and its
  K relabelled ones), keeps the candidates whose rewards r_1..r_p on this context's states
  (the transitions out of s_0..s_{p-1}, those output p has seen) all agree with the context's
  own to within ``IDEAL_TOLERANCE``, and guesses their mean. ``goal_r2_ideal`` is that
  guess's R^2, no fit; ``goal_blind`` the fraction of contexts whose rewards so far rule out
  no candidate at all: rewards that do not depend on the goal (push-v3's, say, until the
  open gripper reaches the puck). With K + 1 the variations of the probed split, the
  candidates are its goals, the prior a belief faces; fewer candidates make the ceiling
  higher (easier to tell apart), and so does a finite set where the rewards tell one number
  of the goal (a distance), which then still singles a candidate out. The states may say
  more (a scripted arm heads for its goal): this is the rewards' share. None without
  relabels.

``per_task`` repeats every figure but accuracy task by task (task -> figure -> position), each
probe fitted on that task's contexts only: a task whose goal sits at a fixed offset from its
initial object position (door, drawer, lever, window) tells nothing about reward-based
inference, and pooled figures would hide it.

Probes (fitted by ``pipelines.probe_fit``) are cross-validated over folds of whole task
variations (``context_groups``): every context is scored by the probe fitted on the folds that
do not hold its variation, features are standardised with the fit side's statistics, and each
metric is computed once on the pooled out-of-fold predictions. For accuracy that equals the
mean of the folds' accuracies weighted by their size; for R^2 pooling matters, since a fold of
one variation has a constant goal (SST 0).
Folds are dealt task by task, so a task with at least ``folds`` variations is never held out as
a whole. ``chance`` is the majority-task rate over the probed contexts (1 / number of tasks when
they are balanced): what predicting the most frequent task scores. A dataset without
``observation.goal`` gives every goal figure None.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from craft_data.contexts import ContextData, load_contexts
from craft_data.features import OBS_STATE, RELABEL_COLUMNS, REWARD
from craft_data.frames import read_info
from craft_data.hub import resolve_dataset
from craft_model import BeliefModel, arrival_rewards, load_belief
from craft_model.modeling_belief import MIN_STD
from pipelines.probe_fit import cross_val_accuracy, cross_val_r2, grouped_folds, r2_score

DEFAULT_POSITIONS = (1, 10, 100, 500, 1000)
DEFAULT_FOLDS = 5
BATCH_FRAMES = 8_192  # frames per inference batch: bounds memory whatever the context length
ACTIVE_KL = 0.05  # nats: a latent dimension with less mean KL to N(0, 1) carries nothing
# reward units: an ideal reader does not tell apart goals whose rewards agree this closely
# (MetaWorld's rewards are 0..10)
IDEAL_TOLERANCE = 1e-3
GOAL_METRICS = ("goal_r2", "goal_r2_state", "goal_r2_joint", "goal_gain",
                "goal_r2_mean", "goal_r2_state_mean", "goal_r2_joint_mean", "goal_gain_mean")
DECODED_GOAL_METRICS = ("goal_r2_decoded", "goal_error_decoded")
REWARD_METRICS = ("reward_r2", "reward_r2_copy", "reward_rmse", "reward_rmse_copy")
IDEAL_METRICS = ("goal_r2_ideal", "goal_blind")
ACCURACY_METRICS = ("accuracy", "accuracy_state", "accuracy_mean", "accuracy_state_mean")
METRICS = (*ACCURACY_METRICS, *GOAL_METRICS, *DECODED_GOAL_METRICS, *REWARD_METRICS,
           "active_dims", *IDEAL_METRICS)
TASK_METRICS = tuple(m for m in METRICS if m not in ACCURACY_METRICS)


@dataclass
class Readout:
    """What the belief (and the data) give at the probe positions, per context: (C, P, ...),
    NaN where the context is not longer than the position (or, for rewards, has no transition
    there, or no reward seen yet for the copy)."""

    mu: np.ndarray  # (C, P, L) latent mean at output p
    running: np.ndarray  # (C, P, L) mean of mu_1..mu_p
    kl: np.ndarray  # (C, P, L) KL(N(mu_p, std_p) || N(0, 1)) per latent dimension
    state: np.ndarray  # (C, P, S) s_p, raw
    state_running: np.ndarray  # (C, P, S) mean of s_0..s_p, raw
    reward_pred: np.ndarray  # (C, P) decoded r_p, in the reward's units
    reward_target: np.ndarray  # (C, P) r_p
    reward_copy: np.ndarray  # (C, P) the last arrival reward output p has seen
    goal_pred: np.ndarray | None = None  # (C, P, G) raw goal decoded from mu_p (goal decoder)
    goal_ideal: np.ndarray | None = None  # (C, P, 3) the ideal reward reader's goal (relabels)
    goal_blind: np.ndarray | None = None  # (C, P) 1.0 where no candidate is ruled out yet


# ------------------------------------------------------------------ reading beliefs


def _batches(lengths: np.ndarray, batch_frames: int) -> list[np.ndarray]:
    """Context indices in batches of similar length (less padding), each about batch_frames."""
    order = np.argsort(lengths, kind="stable")
    batches, current = [], []
    for c in order:
        current.append(c)
        if len(current) * lengths[current[-1]] >= batch_frames:
            batches.append(np.array(current))
            current = []
    if current:
        batches.append(np.array(current))
    return batches


@torch.no_grad()
def _read_batch(belief: BeliefModel, data: ContextData, contexts: np.ndarray,
                lengths: np.ndarray, positions: np.ndarray) -> dict[str, torch.Tensor]:
    """Infer one batch of contexts, truncated to ``lengths`` frames and right-padded."""
    device, dtype = belief.state_mean.device, belief.state_mean.dtype
    T = int(lengths.max())
    t = np.arange(T)
    valid = t[None, :] < lengths[:, None]  # (B, T)
    index = np.where(valid, data.context_starts[contexts, None] + t[None, :], 0)  # pad: frame 0

    def tensor(array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array, device=device)

    states = tensor(data.states[index]).to(dtype)
    next_rewards = tensor(np.where(valid, data.next_rewards[index], 0.0)).to(dtype)
    resets = tensor(data.resets[index] & valid)
    resets[:, 0] = True  # a context starts an episode, as the model reads it
    actions = None
    if belief.uses_actions:
        actions = tensor(data.actions[index]).to(dtype)
    mu, std = belief.infer(states, arrival_rewards(next_rewards, resets), resets, actions)

    # positions this batch's padding reaches are clamped here and masked as NaN by the caller
    p = torch.as_tensor(np.minimum(positions, T - 1), device=device)  # (P,)
    running = mu[:, 1:].cumsum(1)[:, p - 1] / p[None, :, None].to(dtype)
    mu_p, std_p = mu[:, p], std[:, p]  # (B, P, L)
    kl = 0.5 * (mu_p.pow(2) + std_p.pow(2) - 1.0) - std_p.clamp(min=MIN_STD).log()
    s = belief.normalize_states(states)  # the decoders read normalised states, as in the ELBO
    action_prev = None if actions is None else actions[:, p - 1]
    pred = belief.reward_decoder(mu_p, s[:, p - 1], s[:, p], action_prev)  # (B, P)
    out = {"mu": mu_p, "running": running, "kl": kl,
           "reward_pred": belief.reward_from_target(pred), "reward_target": next_rewards[:, p - 1]}
    if belief.goal_decoder is not None:  # the decoder's normalised goal, back to raw units
        out["goal_pred"] = belief.goal_decoder(mu_p) * belief.goal_std + belief.goal_mean
    return out


def last_seen_reward(data: ContextData, frames: np.ndarray,
                     lag: int) -> tuple[np.ndarray, np.ndarray]:
    """The newest arrival reward output p (at frame f = start + p) has seen, and its frame.

    Output p has seen the arrival rewards of frames start..f - lag (``reward_lag``); a reset's
    is 0 by construction, not a reward, so the copy takes the newest non-reset one. The frame
    is -1 where there is none; the caller drops frames of another context.
    """
    n = len(data.states)
    has_arrival = ~data.resets.copy()
    has_arrival[data.context_starts] = False  # a context's first frame starts an episode
    arrival = np.r_[np.nan, data.next_rewards[:-1]].astype(np.float64)  # rho_f = r of f-1
    source = np.where(has_arrival, np.arange(n), -1)
    newest = np.maximum.accumulate(source)  # (N,) newest frame <= f with an arrival reward
    before = np.where(frames - lag >= 0, newest[np.maximum(frames - lag, 0)], -1)
    return np.where(before >= 0, arrival[np.maximum(before, 0)], np.nan), before


def ideal_reward_reader(data: ContextData, positions: Sequence[int],
                        tolerance: float = IDEAL_TOLERANCE
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    """The ideal reward reader's goal (C, P, 3) and whether it is blind (C, P) at ``positions``
    (see ``goal_r2_ideal`` in the module docstring); NaN where a context is not longer than
    the position. None for data without relabels and their goals."""
    if data.goals is None or data.relabel_rewards is None or data.relabel_goals is None:
        return None
    positions = np.asarray(positions, np.int64)
    C, P = data.num_contexts, len(positions)
    estimate, blind = np.full((C, P, 3), np.nan), np.full((C, P), np.nan)
    # NaN (padding views) compares False below, so a padding view is never a candidate
    disagree = np.abs(data.relabel_rewards.astype(np.float64)
                      - data.next_rewards.astype(np.float64)[:, None])  # (N, K)
    for c in range(C):
        start, length = int(data.context_starts[c]), int(data.context_lengths[c])
        here = np.flatnonzero(positions < length)
        if not len(here):
            continue
        views = np.flatnonzero(data.relabel_groups[c] != -1)  # (K',) real relabelled views
        # worst disagreement over r_1..r_{t+1}, the rewards of frames start..start + t
        worst = np.maximum.accumulate(disagree[start:start + length, views], axis=0)  # (T, K')
        goals = np.concatenate([data.goals[start][None], data.relabel_goals[start, views]])
        agree = np.concatenate([np.ones((len(here), 1), bool),
                                worst[positions[here] - 1] <= tolerance], axis=1)  # (P', 1+K')
        estimate[c, here] = agree @ goals.astype(np.float64) / agree.sum(1, keepdims=True)
        blind[c, here] = agree.all(1)
    return estimate, blind


def read_beliefs(belief: BeliefModel, data: ContextData, positions: Sequence[int],
                 batch_frames: int = BATCH_FRAMES) -> Readout:
    """Latent means, running means and decoded rewards at ``positions`` of every context.

    Runs ``belief.infer`` in eval mode in batches of about ``batch_frames`` frames; contexts are
    cut after the last position needed, which causality makes exact.
    """
    positions = np.asarray(positions, np.int64)
    C, P, L = data.num_contexts, len(positions), belief.config.latent_dim
    lengths = np.minimum(data.context_lengths, positions.max() + 1)
    out = {"mu": np.full((C, P, L), np.nan), "running": np.full((C, P, L), np.nan),
           "kl": np.full((C, P, L), np.nan),
           "reward_pred": np.full((C, P), np.nan), "reward_target": np.full((C, P), np.nan)}
    if belief.goal_decoder is not None:
        out["goal_pred"] = np.full((C, P, belief.config.goal_dim), np.nan)
    readable = np.flatnonzero(lengths > positions.min())  # shorter ones have no probe position
    was_training = belief.training
    belief.eval()
    try:
        for batch_index in _batches(lengths[readable], batch_frames):
            contexts = readable[batch_index]
            batch = _read_batch(belief, data, contexts, lengths[contexts], positions)
            for key, value in batch.items():
                out[key][contexts] = value.double().cpu().numpy()
    finally:
        belief.train(was_training)

    present = positions[None, :] < data.context_lengths[:, None]  # (C, P)
    starts = data.context_starts[:, None]
    last_frame = len(data.states) - 1
    frame = np.minimum(starts + positions[None, :], last_frame)  # (C, P), clipped where absent
    frame_before = np.minimum(starts + positions[None, :] - 1, last_frame)
    transition = present & ~data.episode_last[frame_before]  # p-1 -> p inside an episode

    out["state"] = data.states[frame].astype(np.float64)  # (C, P, S)
    # mean of s_0..s_p: a cumulative sum with a leading zero row, read at both ends
    cumulative = np.concatenate([np.zeros((1, data.state_dim)),
                                 np.cumsum(data.states, 0, dtype=np.float64)])
    out["state_running"] = ((cumulative[frame + 1] - cumulative[data.context_starts[:, None]])
                            / (positions[None, :, None] + 1.0))
    copy, source = last_seen_reward(data, frame, belief.reward_lag)
    copy = np.where(source >= starts, copy, np.nan)  # never a reward of another context
    out["reward_copy"] = copy
    for key in ("mu", "running", "kl", "state", "state_running", "goal_pred"):
        if key in out:
            out[key][~present] = np.nan
    for key in ("reward_pred", "reward_target", "reward_copy"):
        out[key][~transition] = np.nan
    ideal = ideal_reward_reader(data, positions)
    if ideal is not None:
        out["goal_ideal"], out["goal_blind"] = ideal
    return Readout(**out)


# ------------------------------------------------------------------ public API


def _check_positions(positions: Sequence[int], data: ContextData,
                     belief: BeliefModel) -> list[int]:
    """The requested positions that some context reaches (and the model can read)."""
    wanted = sorted({int(p) for p in positions})
    if not wanted or wanted[0] < 1:
        raise ValueError(f"probe positions must be >= 1 (output 0 is the prior), got "
                         f"{list(positions)}")
    longest = min(data.max_context_len, belief.config.max_context_len)
    kept = [p for p in wanted if p < longest]
    if not kept:
        raise ValueError(f"positions {wanted} are beyond every context: the longest has "
                         f"{data.max_context_len} frames (positions 0..{data.max_context_len - 1})"
                         f" and the model reads at most {belief.config.max_context_len}")
    return kept


def _gain(joint: float | None, alone: float | None) -> float | None:
    return None if joint is None or alone is None else joint - alone


def _rmse(target: np.ndarray, pred: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean((target - pred) ** 2))) if len(target) else None


def _figures(readout: Readout, i: int, here: np.ndarray, labels: np.ndarray, fold: np.ndarray,
             goals: np.ndarray | None, n_classes: int | None) -> dict[str, float | int | None]:
    """Every figure at position index ``i`` over the contexts ``here`` (accuracy only with
    ``n_classes``; goal figures None without ``goals``, (C, P, 3) at the positions)."""
    figures: dict[str, float | int | None] = {}
    mu, running = readout.mu[here, i], readout.running[here, i]
    state, history = readout.state[here, i], readout.state_running[here, i]
    if n_classes is not None:
        for name, x in (("accuracy", mu), ("accuracy_state", state),
                        ("accuracy_mean", running),
                        ("accuracy_state_mean", np.concatenate([state, history], axis=1))):
            figures[name] = cross_val_accuracy(x, labels[here], fold[here], n_classes)
    if goals is None:
        figures.update(dict.fromkeys(GOAL_METRICS))
    else:
        goal = goals[here, i]
        ok = np.isfinite(goal).all(1)

        def r2(*features: np.ndarray) -> float | None:
            return cross_val_r2(np.concatenate(features, axis=1)[ok], goal[ok], fold[here][ok])

        for suffix, latent, states in (("", mu, (state,)), ("_mean", running, (state, history))):
            alone, joint = r2(*states), r2(*states, latent)
            figures.update({f"goal_r2{suffix}": r2(latent), f"goal_r2_state{suffix}": alone,
                            f"goal_r2_joint{suffix}": joint,
                            f"goal_gain{suffix}": _gain(joint, alone)})
    figures.update(dict.fromkeys(DECODED_GOAL_METRICS))
    if goals is not None and readout.goal_pred is not None:
        goal, decoded = goals[here, i], readout.goal_pred[here, i]
        ok = np.isfinite(goal).all(1) & np.isfinite(decoded).all(1)
        if ok.any():
            figures["goal_r2_decoded"] = r2_score(goal[ok], decoded[ok])
            figures["goal_error_decoded"] = float(np.sqrt(((goal[ok] - decoded[ok]) ** 2)
                                                          .mean()))
    target, pred = readout.reward_target[here, i], readout.reward_pred[here, i]
    copy = readout.reward_copy[here, i]
    has_target = np.isfinite(target)
    both = has_target & np.isfinite(copy)
    figures["reward_r2"] = r2_score(target[has_target], pred[has_target])
    figures["reward_r2_copy"] = r2_score(target[both], copy[both])
    figures["reward_rmse"] = _rmse(target[has_target], pred[has_target])
    figures["reward_rmse_copy"] = _rmse(target[both], copy[both])
    kl = readout.kl[here, i]
    figures["active_dims"] = int((kl.mean(0) > ACTIVE_KL).sum()) if len(kl) else None
    figures.update(dict.fromkeys(IDEAL_METRICS))
    if goals is not None and readout.goal_ideal is not None:
        figures.update(_ideal_figures(goals[here, i], readout.goal_ideal[here, i],
                                      readout.goal_blind[here, i]))
    return figures


def _goals_at(data: ContextData, positions: Sequence[int]) -> np.ndarray:
    """(C, P, 3) every context's goal at ``positions`` (clipped to the last frame where a
    context is shorter: the figures leave those contexts out)."""
    frames = np.minimum(data.context_starts[:, None] + np.asarray(positions)[None, :],
                        len(data.goals) - 1)
    return data.goals[frames].astype(np.float64)


def _ideal_figures(goal: np.ndarray, ideal: np.ndarray, blind: np.ndarray) -> dict:
    """``goal_r2_ideal`` and ``goal_blind`` over contexts with a goal and a guess: (M, 3),
    (M, 3), (M,); empty if there are none."""
    ok = np.isfinite(goal).all(1) & np.isfinite(ideal).all(1)
    if not ok.any():
        return {}
    return {"goal_r2_ideal": r2_score(goal[ok], ideal[ok]),
            "goal_blind": float(blind[ok].mean())}


def ideal_reward_figures(data: ContextData, positions: Sequence[int],
                         tolerance: float = IDEAL_TOLERANCE) -> dict:
    """The ideal reward reader's figures alone, no belief needed (``bench/goal_ceiling.py``):
    metric -> position -> value over every context, and ``per_task`` (task -> metric ->
    position -> value), as :func:`probe_beliefs` gives them. ``data`` must be loaded with
    relabels and goals."""
    ideal = ideal_reward_reader(data, positions, tolerance)
    if ideal is None:
        raise ValueError("the ideal reward reader needs relabelled rewards and their goals: "
                         "collect with craft collect --relabel K, load with_relabels=True "
                         "and with_goals=True")
    estimate, blind = ideal
    positions = [int(p) for p in positions]
    goals = _goals_at(data, positions)
    tasks = np.asarray(data.context_tasks)
    result: dict = {m: {} for m in IDEAL_METRICS}
    result["per_task"] = {str(t): {m: {} for m in IDEAL_METRICS} for t in np.unique(tasks)}
    for i, p in enumerate(positions):
        reaches = data.context_lengths > p
        for where, figures in ((reaches, result), *(
                (reaches & (tasks == t), result["per_task"][t]) for t in result["per_task"])):
            values = _ideal_figures(goals[where, i], estimate[where, i], blind[where, i])
            for m in IDEAL_METRICS:
                figures[m][p] = values.get(m)
    return result


def probe_beliefs(belief: BeliefModel, data: ContextData,
                  positions: Sequence[int] = DEFAULT_POSITIONS, folds: int = DEFAULT_FOLDS,
                  seed: int = 0, batch_frames: int = BATCH_FRAMES) -> dict:
    """Linear probes of the belief along ``data``'s contexts (see the module docstring).

    Returns a JSON-ready dict: each metric maps position -> value (None where it cannot be
    computed, e.g. one variation left at that position), positions no context reaches are left
    out; every goal metric is None when ``data`` has no goals. ``per_task`` maps task ->
    metric -> position -> value, the same figures (but accuracy) on each task's contexts.
    """
    if data.state_dim != belief.config.state_dim:
        raise ValueError(f"the dataset's states have {data.state_dim} dimensions, the model "
                         f"reads {belief.config.state_dim}: is state_key right?")
    if belief.uses_actions and data.actions is None:
        raise ValueError(f"this {belief.model_type} model reads actions; load the contexts "
                         "with with_actions=True")
    kept = _check_positions(positions, data, belief)
    task_names, labels = np.unique(np.asarray(data.context_tasks), return_inverse=True)
    tasks = [str(t) for t in task_names]
    fold = grouped_folds(data.context_groups, labels, folds, seed)
    readout = read_beliefs(belief, data, kept, batch_frames)
    goals = None
    if data.goals is not None and np.isfinite(data.goals).all(1).any():
        goals = _goals_at(data, kept)

    result: dict = {metric: {} for metric in METRICS}
    result["contexts"], result["variations"] = {}, {}
    per_task: dict = {task: {metric: {} for metric in TASK_METRICS} for task in tasks}
    for i, p in enumerate(kept):
        reaches = data.context_lengths > p
        here = np.flatnonzero(reaches)
        result["contexts"][p] = len(here)
        result["variations"][p] = len(np.unique(data.context_groups[here]))
        for metric, value in _figures(readout, i, here, labels, fold, goals,
                                      len(tasks)).items():
            result[metric][p] = value
        for k, task in enumerate(tasks):
            of_task = np.flatnonzero(reaches & (labels == k))
            for metric, value in _figures(readout, i, of_task, labels, fold, goals,
                                          None).items():
                per_task[task][metric][p] = value
    if goals is None:
        for metrics in (result, *per_task.values()):
            metrics.update(dict.fromkeys((*GOAL_METRICS, *DECODED_GOAL_METRICS,
                                          *IDEAL_METRICS)))
    majority = np.bincount(labels).max() / len(labels)
    result.update(chance=float(majority), tasks=tasks, positions=kept,
                  folds=int(fold.max()) + 1, model_type=belief.model_type, per_task=per_task)
    return result


def probe_run(run: str | Path, dataset: str | Path, state_key: str = OBS_STATE,
              reward_key: str = REWARD, positions: Sequence[int] = DEFAULT_POSITIONS,
              folds: int = DEFAULT_FOLDS, seed: int = 0, device: str = "cpu") -> dict:
    """``craft probe RUN DATASET``: load the run's belief and the dataset, then probe."""
    belief = load_belief(run, device=device)
    features = read_info(resolve_dataset(dataset))["features"]
    # the ideal reward reader's figures need every relabel column
    relabelled = reward_key == REWARD and all(k in features for k in RELABEL_COLUMNS)
    data = load_contexts([dataset], state_key=state_key, reward_key=reward_key,
                         with_actions=belief.uses_actions, with_goals=True,
                         with_relabels=relabelled)
    return {"run": str(run), "dataset": str(dataset),
            **probe_beliefs(belief, data, positions, folds, seed)}


PER_TASK_ROWS = ("goal_r2_state", "goal_r2_joint", "goal_gain", *REWARD_METRICS, *IDEAL_METRICS)


def format_probe(result: dict) -> str:
    """A text table: one row per metric, one column per position, then, with several tasks,
    the goal and reward figures of each task, then chance and sizes."""
    positions = result["positions"]
    header = ["metric", *(f"p={p}" for p in positions)]

    def cell(values: dict | None, p: int, fmt: str = "{:.3f}") -> str:
        value = None if values is None else values.get(p)
        return "-" if value is None else fmt.format(value)

    def metric_row(name: str, values: dict | None, metric: str) -> list[str]:
        fmt = "{:d}" if metric == "active_dims" else "{:.3f}"
        return [name, *(cell(values, p, fmt) for p in positions)]

    def computed(metric: str) -> bool:
        return any(v is not None for v in (result[metric] or {}).values())

    optional = (*DECODED_GOAL_METRICS, *IDEAL_METRICS)  # shown only where the model/data have them
    shown = [m for m in METRICS if m not in optional or computed(m)]
    rows = [header] + [metric_row(m, result[m], m) for m in shown]
    rows.append(["contexts", *(cell(result["contexts"], p, "{:d}") for p in positions)])
    rows.append(["variations", *(cell(result["variations"], p, "{:d}") for p in positions)])
    per_task = result.get("per_task") or {}
    if len(per_task) > 1:
        for task, figures in per_task.items():
            rows += [metric_row(f"{task}: {m}", figures[m], m) for m in PER_TASK_ROWS
                     if m not in optional or computed(m)]
    widths = [max(len(row[j]) for row in rows) for j in range(len(header))]
    lines = ["  ".join(c.ljust(w) if j == 0 else c.rjust(w)
                       for j, (c, w) in enumerate(zip(row, widths, strict=True))).rstrip()
             for row in rows]
    title = " on ".join(str(result[k]) for k in ("run", "dataset") if k in result)
    footer = [f"chance accuracy (majority task): {result['chance']:.3f}; "
              f"{len(result['tasks'])} task(s): {', '.join(result['tasks'])}",
              f"{result['folds']} folds of held-out task variations; '-': not computable "
              f"(no goals, constant target or too few variations)",
              "goal_gain = goal_r2_joint ([s_p, mu_p]) - goal_r2_state (s_p): what the belief "
              "adds to the state; reward_r2 is evidence only above reward_r2_copy (the last "
              "reward seen)"]
    if computed("goal_r2_ideal"):
        footer.append("goal_r2_ideal: the goal an ideal reader of the rewards seen would "
                      "give, among the context's own and relabelled goals (the rewards' "
                      "ceiling); goal_blind: the share of contexts whose rewards rule out none")
    head = [f"probe of {result['model_type']} belief" + (f": {title}" if title else "")]
    return "\n".join(head + lines + footer)
