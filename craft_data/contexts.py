"""Training contexts from LeRobot datasets: frames as contiguous arrays, grouped into contexts.

A context is what the belief model reads in one go: a meta-episode (consecutive episodes sharing a
``meta_episode_index``, as ``craft collect`` writes them) or, for a dataset without meta-episode
columns, one episode. Frames are read with pyarrow (``craft_data.frames``), never one by one, and
only the columns named, so image and video columns are never decoded.

Frame t holds s_t and ``next.reward`` r_{t+1} (LeRobot's convention); ``resets[t]`` says s_t is
the first state of an episode; ``episode_last[t]`` says the pair (t, t+1) crosses an episode
boundary and is no transition (its reward is still r_{t+1} of the episode's last step).

Relabelled views (``with_relabels``, datasets of ``craft collect --relabel K``): a context's
view 0 is its own rewards; views 1..K are the same states with ``next.reward_relabel``, the
rewards the same steps would have earned under K other variations' goals of the same task
(BOReL's reward relabelling). The states are stored once; a view only picks the reward column.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from craft_data.features import (
    ACTION,
    DONE,
    META_EPISODE_INDEX,
    OBS_GOAL,
    OBS_GOAL_RELABEL,
    OBS_STATE,
    REWARD,
    REWARD_RELABEL,
    VARIATION_INDEX,
    VARIATION_INDEX_RELABEL,
)
from craft_data.frames import read_columns, read_info, read_tasks
from craft_data.hub import resolve_dataset

# a relabelled view whose goal's variation has no context of its own in the data: it can be
# in no validation split, so it is never held out
UNSEEN_GROUP = -2


@dataclass
class ContextData:
    """Every frame of the datasets read, in order, with context and episode structure."""

    states: np.ndarray  # (N, S) float32
    next_rewards: np.ndarray  # (N,) float32, r_{t+1}
    resets: np.ndarray  # (N,) bool: first frame of an episode
    episode_last: np.ndarray  # (N,) bool: last frame of an episode
    context_starts: np.ndarray  # (C,) int64, first frame of each context
    context_lengths: np.ndarray  # (C,) int64
    context_tasks: list[str]  # (C,) task name of each context
    context_groups: np.ndarray  # (C,) int64: contexts of one task variation share a group
    actions: np.ndarray | None = None  # (N, A) float32 where the datasets have them
    # (N, 3): privileged, for probes and for a belief's goal supervision (beta_goal > 0);
    # NaN in frames of a dataset without the column
    goals: np.ndarray | None = None
    sources: list[str] = field(default_factory=list)
    context_sources: np.ndarray | None = None  # (C,) int64: each context's index in sources
    # with_relabels: K relabelled views of every context (see the module docstring)
    relabel_rewards: np.ndarray | None = None  # (N, K) float32, r_{t+1} under view k+1's goal
    relabel_goals: np.ndarray | None = None  # (N, K, 3) (with goals): privileged, as goals
    relabel_groups: np.ndarray | None = None  # (C, K) int64: the group of view k+1's goal

    @property
    def state_dim(self) -> int:
        return self.states.shape[1]

    @property
    def action_dim(self) -> int | None:
        return None if self.actions is None else self.actions.shape[1]

    @property
    def num_contexts(self) -> int:
        return len(self.context_starts)

    @property
    def max_context_len(self) -> int:
        return int(self.context_lengths.max())

    def split_by_group(self, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Context indices (train, val) with whole task variations held out for validation."""
        groups = np.unique(self.context_groups)
        rng = np.random.default_rng(seed)
        n_val = int(round(len(groups) * val_fraction))
        if val_fraction > 0 and n_val == 0 and len(groups) > 1:
            n_val = 1
        val_groups = rng.permutation(groups)[:n_val]
        is_val = np.isin(self.context_groups, val_groups)
        return np.flatnonzero(~is_val), np.flatnonzero(is_val)

    def views(self, contexts: np.ndarray, held_out_groups: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """(context, view) pairs of ``contexts``, as two arrays: each context's own rewards
        (view 0) and, with relabels, its views 1..K, less those whose goal is of a group in
        ``held_out_groups`` (a validation variation's goal must not reach training through
        another variation's states)."""
        contexts = np.asarray(contexts, np.int64)
        if self.relabel_groups is None:
            return contexts, np.zeros(len(contexts), np.int64)
        k = self.relabel_groups.shape[1]
        groups = self.relabel_groups[contexts]  # (M, K)
        usable = np.ones((len(contexts), 1 + k), bool)
        usable[:, 1:] = groups != -1  # -1: padding, a dataset with fewer relabels
        if held_out_groups is not None:
            usable[:, 1:] &= ~np.isin(groups, held_out_groups)
        rows, views = np.nonzero(usable)
        return contexts[rows], views.astype(np.int64)

    def select(self, contexts: np.ndarray) -> ContextData:
        """A ContextData of only ``contexts`` (their frames copied, in order)."""
        frames = self.frame_indices(contexts)
        lengths = self.context_lengths[contexts]
        return ContextData(
            states=self.states[frames], next_rewards=self.next_rewards[frames],
            resets=self.resets[frames], episode_last=self.episode_last[frames],
            context_starts=np.r_[0, np.cumsum(lengths)[:-1]].astype(np.int64),
            context_lengths=lengths, context_tasks=[self.context_tasks[c] for c in contexts],
            context_groups=self.context_groups[contexts],
            actions=None if self.actions is None else self.actions[frames],
            goals=None if self.goals is None else self.goals[frames], sources=self.sources,
            context_sources=None if self.context_sources is None
            else self.context_sources[contexts],
            relabel_rewards=None if self.relabel_rewards is None
            else self.relabel_rewards[frames],
            relabel_goals=None if self.relabel_goals is None else self.relabel_goals[frames],
            relabel_groups=None if self.relabel_groups is None
            else self.relabel_groups[contexts])

    def frame_indices(self, contexts: np.ndarray) -> np.ndarray:
        return np.concatenate([np.arange(self.context_starts[c],
                                         self.context_starts[c] + self.context_lengths[c])
                               for c in contexts]) if len(contexts) else np.zeros(0, np.int64)


@dataclass(frozen=True)
class Normalization:
    """Statistics that the belief model normalises its inputs with (stored in its checkpoint)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    reward_mean: float
    reward_std: float
    # of the goals, where every frame of ``contexts`` has one (None otherwise)
    goal_mean: np.ndarray | None = None
    goal_std: np.ndarray | None = None

    @classmethod
    def of(cls, data: ContextData, contexts: np.ndarray,
           reward_transform: Callable[[np.ndarray], np.ndarray] | None = None) -> Normalization:
        """The statistics of ``contexts``' frames; the reward's of ``reward_transform(r)``
        where given (the scale a model reads its rewards on), of r otherwise."""
        frames = data.frame_indices(contexts)
        goal_mean = goal_std = None
        if data.goals is not None and np.isfinite(data.goals[frames]).all():
            goals = data.goals[frames].astype(np.float64)
            goal_mean, goal_std = goals.mean(0).astype(np.float32), goals.std(0)
            goal_std = np.where(goal_std < 1e-6, 1.0, goal_std).astype(np.float32)
        states = data.states[frames].astype(np.float64)
        rewards = data.next_rewards[frames].astype(np.float64)
        if reward_transform is not None:
            rewards = np.asarray(reward_transform(rewards), np.float64)
        # constant dims (the zeroed goal) keep std 1: normalising them must not divide by zero
        std = states.std(0)
        std[std < 1e-6] = 1.0
        reward_std = float(rewards.std()) if rewards.std() > 1e-6 else 1.0
        return cls(states.mean(0).astype(np.float32), std.astype(np.float32),
                   float(rewards.mean()), reward_std, goal_mean, goal_std)


@dataclass
class Batch:
    """Padded windows of contexts, numpy arrays of shape (B, T, ...)."""

    states: np.ndarray  # (B, T, S)
    next_rewards: np.ndarray  # (B, T)
    resets: np.ndarray  # (B, T) bool; a window starts with a reset (a context start)
    target_mask: np.ndarray  # (B, T) bool: frame t -> t+1 is a transition inside the window
    valid: np.ndarray  # (B, T) bool: real frame, not padding
    actions: np.ndarray | None = None  # (B, T, A)
    goals: np.ndarray | None = None  # (B, T, 3) privileged: the goal of the rewards' task


def _check_finite(name: str, values: np.ndarray, episode_index: np.ndarray, source: str) -> None:
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        episodes = np.unique(episode_index[bad])
        raise ValueError(f"{source}: {name} has NaN or infinite values in episode "
                         f"{episodes[0]}" + (f" (and {len(episodes) - 1} more)"
                                             if len(episodes) > 1 else ""))


def load_contexts(
    datasets: list[str | Path],
    state_key: str = OBS_STATE,
    reward_key: str = REWARD,
    with_actions: bool = False,
    with_goals: bool = False,
    with_relabels: bool = False,
) -> ContextData:
    """Read ``datasets`` (local directories or hub repo ids) into one :class:`ContextData`.

    ``with_actions`` requires the ``action`` column in every dataset (models that decode states
    from actions). ``with_goals`` reads ``observation.goal`` where present (probes).
    ``with_relabels`` requires the relabel columns of ``craft collect --relabel`` in every
    dataset and reads them as relabelled views (datasets with fewer relabels are padded).
    """
    if with_relabels and reward_key != REWARD:
        raise ValueError(f"relabelled rewards are those of {REWARD!r}; they cannot go with "
                         f"the reward column {reward_key!r}")
    parts = []
    group_offset = 0
    for name in datasets:
        root = resolve_dataset(name)
        features = read_info(root)["features"]
        for key in (state_key, reward_key):
            if key not in features:
                raise ValueError(f"{name} has no column {key!r}; its columns are: "
                                 f"{', '.join(features)}")
        if with_actions and ACTION not in features:
            raise ValueError(f"{name} has no {ACTION!r} column, which this model needs; "
                             f"its columns are: {', '.join(features)}")
        optional = [k for k in (DONE, META_EPISODE_INDEX, VARIATION_INDEX) if k in features]
        if with_goals and OBS_GOAL in features:
            optional.append(OBS_GOAL)
        if with_relabels:
            if REWARD_RELABEL not in features or VARIATION_INDEX_RELABEL not in features:
                raise ValueError(f"{name} has no relabelled rewards ({REWARD_RELABEL}); "
                                 "collect it with craft collect --relabel K, or train on it "
                                 "without --relabel")
            optional += [REWARD_RELABEL, VARIATION_INDEX_RELABEL]
            if with_goals and OBS_GOAL_RELABEL in features:
                optional.append(OBS_GOAL_RELABEL)
        columns = [state_key, reward_key, "episode_index", "task_index", *optional]
        if with_actions:
            columns.append(ACTION)
        cols = read_columns(root, columns)
        episode = cols["episode_index"].reshape(-1)
        _check_finite(state_key, cols[state_key], episode, str(name))
        _check_finite(reward_key, cols[reward_key], episode, str(name))
        if with_relabels:
            _check_finite(REWARD_RELABEL, cols[REWARD_RELABEL], episode, str(name))
        tasks = read_tasks(root)
        parts.append((str(name), cols, episode, tasks, group_offset))
        group_offset += int(episode.max()) + 1

    state_dims = {p[1][state_key].shape[1] for p in parts}
    if len(state_dims) > 1:
        raise ValueError(f"the datasets' {state_key} sizes differ: {sorted(state_dims)}")
    data = _assemble(parts, state_key, reward_key, with_actions, with_goals)
    if with_relabels:
        _add_relabels(data, parts, with_goals)
    return data


def _add_relabels(data: ContextData, parts, with_goals: bool) -> None:
    """The relabelled views of every part, padded to the most relabels of any part (padding:
    group -1, rewards NaN, never a view)."""
    # lerobot stores a (1,) feature as a scalar column: K = 1 reads back 1-D
    k = max(p[1][REWARD_RELABEL].reshape(len(p[2]), -1).shape[1] for p in parts)
    rewards, goals, groups = [], [], []
    first_context = 0
    for _source, cols, episode, _tasks, _offset in parts:
        n = len(episode)
        own = cols[REWARD_RELABEL].reshape(n, -1).astype(np.float32, copy=False)
        reward = np.full((n, k), np.nan, np.float32)
        reward[:, :own.shape[1]] = own
        rewards.append(reward)
        if with_goals:
            goal = np.full((n, k, 3), np.nan, np.float32)
            if OBS_GOAL_RELABEL in cols:
                goal[:, :own.shape[1]] = cols[OBS_GOAL_RELABEL].reshape(n, own.shape[1], 3)
            goals.append(goal)
        # the part's contexts are the next ones of data, in order
        starts = data.context_starts[first_context:] - data.context_starts[first_context]
        starts = starts[starts < n]
        contexts = np.arange(first_context, first_context + len(starts))
        first_context += len(starts)
        group = np.full((len(starts), k), -1, np.int64)
        group[:, :own.shape[1]] = _relabel_groups(cols, starts, data.context_groups[contexts])
        groups.append(group)
    data.relabel_rewards = np.concatenate(rewards)
    data.relabel_goals = np.concatenate(goals) if with_goals else None
    data.relabel_groups = np.concatenate(groups)


def _relabel_groups(cols: dict, starts: np.ndarray, context_groups: np.ndarray) -> np.ndarray:
    """(C, K): the group of the context whose variation (same task) each relabelled view's goal
    is; :data:`UNSEEN_GROUP` where the part has no context of that variation."""
    relabel = cols[VARIATION_INDEX_RELABEL].reshape(len(cols[REWARD_RELABEL]), -1)[starts]
    if VARIATION_INDEX not in cols:
        return np.full(relabel.shape, UNSEEN_GROUP, np.int64)
    task = cols["task_index"].reshape(-1)[starts]
    variation = cols[VARIATION_INDEX].reshape(-1)[starts]
    group_of = {(int(t), int(v)): int(g) for t, v, g in zip(task, variation, context_groups,
                                                            strict=True)}
    return np.array([[group_of.get((int(t), int(v)), UNSEEN_GROUP) for v in row]
                     for t, row in zip(task, relabel, strict=True)], np.int64).reshape(
                         relabel.shape)


def _assemble(parts, state_key, reward_key, with_actions, with_goals) -> ContextData:
    states, rewards, resets, lasts, actions, goals = [], [], [], [], [], []
    starts, lengths, ctx_tasks, ctx_groups, ctx_sources = [], [], [], [], []
    offset = 0
    for source, (_name, cols, episode, tasks, group_offset) in enumerate(parts):
        n = len(episode)
        reset = np.ones(n, bool)
        reset[1:] = episode[1:] != episode[:-1]
        if DONE in cols:  # a done inside an episode also ends it
            reset[1:] |= cols[DONE].reshape(-1)[:-1].astype(bool)
        last = np.roll(reset, -1)
        last[-1] = True
        if META_EPISODE_INDEX in cols:
            context_id = cols[META_EPISODE_INDEX].reshape(-1)
        else:
            context_id = np.cumsum(reset)
        context_start = np.flatnonzero(np.r_[True, context_id[1:] != context_id[:-1]])
        context_len = np.diff(np.r_[context_start, n])
        task_index = cols["task_index"].reshape(-1)
        if VARIATION_INDEX in cols:  # hold out whole task variations
            keys = task_index * 1_000_003 + cols[VARIATION_INDEX].reshape(-1)
            _, group = np.unique(keys[context_start], return_inverse=True)
        else:  # nothing says which contexts share a variation: each is its own
            group = np.arange(len(context_start))
        states.append(cols[state_key].astype(np.float32, copy=False))
        rewards.append(cols[reward_key].reshape(-1).astype(np.float32, copy=False))
        resets.append(reset)
        lasts.append(last)
        if with_actions:
            actions.append(cols[ACTION].astype(np.float32, copy=False))
        if with_goals:
            goals.append(cols[OBS_GOAL].astype(np.float32, copy=False) if OBS_GOAL in cols
                         else np.full((n, 3), np.nan, np.float32))
        starts.append(context_start + offset)
        lengths.append(context_len)
        ctx_tasks += [tasks.get(int(t), str(t)) for t in task_index[context_start]]
        ctx_groups.append(group + group_offset)
        ctx_sources.append(np.full(len(context_start), source, np.int64))
        offset += n
    return ContextData(
        states=np.concatenate(states), next_rewards=np.concatenate(rewards),
        resets=np.concatenate(resets), episode_last=np.concatenate(lasts),
        context_starts=np.concatenate(starts).astype(np.int64),
        context_lengths=np.concatenate(lengths).astype(np.int64), context_tasks=ctx_tasks,
        context_groups=np.concatenate(ctx_groups).astype(np.int64),
        actions=np.concatenate(actions) if with_actions else None,
        goals=np.concatenate(goals) if with_goals else None,
        sources=[p[0] for p in parts],
        context_sources=np.concatenate(ctx_sources),
    )


def sample_windows(data: ContextData, contexts: np.ndarray, batch_size: int, context_len: int,
                   rng: np.random.Generator, views: np.ndarray | None = None,
                   weights: np.ndarray | None = None) -> Batch:
    """``batch_size`` random windows of at most ``context_len`` frames from ``contexts``.

    A window of a longer context starts at a random frame; a shorter context is taken whole and
    padded at the end (``valid`` False). ``views`` (one per entry of ``contexts``, as
    :meth:`ContextData.views` gives them): the rewards of that view, 0 the context's own; the
    same random draws either way. ``weights`` (one per entry, summing to 1): how likely each
    entry is to give a window; None: equally likely.
    """
    pick = (rng.integers(0, len(contexts), batch_size) if weights is None
            else rng.choice(len(contexts), batch_size, p=weights))
    chosen = contexts[pick]
    lengths = data.context_lengths[chosen]
    take = np.minimum(lengths, context_len)
    offsets = rng.integers(0, lengths - take + 1)
    starts = data.context_starts[chosen] + offsets
    t = np.arange(context_len)
    valid = t[None, :] < take[:, None]  # (B, T)
    index = np.where(valid, starts[:, None] + t[None, :], 0)  # padding reads frame 0, masked
    resets = data.resets[index] & valid
    resets[:, 0] = True  # a window starts a context: the belief starts from its prior
    last_in_window = t[None, :] == (take - 1)[:, None]
    target_mask = valid & ~data.episode_last[index] & ~last_in_window
    rewards = data.next_rewards[index]
    goals = None if data.goals is None else data.goals[index]
    if views is not None:
        view = views[pick]
        rows = np.flatnonzero(view > 0)
        if len(rows):
            rewards[rows] = data.relabel_rewards[index[rows], (view[rows] - 1)[:, None]]
            if goals is not None:  # a relabelled view's task is its goal's
                goals[rows] = (np.nan if data.relabel_goals is None else
                               data.relabel_goals[index[rows], (view[rows] - 1)[:, None]])
    return Batch(
        states=data.states[index], next_rewards=np.where(valid, rewards, 0.0),
        resets=resets, target_mask=target_mask, valid=valid,
        actions=None if data.actions is None else data.actions[index], goals=goals,
    )
