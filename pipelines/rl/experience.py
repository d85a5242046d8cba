"""``RUN/experience/``: a ``craft finetune`` run's meta-episodes as a LeRobot dataset, and the
belief's replay buffer rebuilt from it on ``--resume``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from craft_data.benchmarks import ACTION_DIM, STATE_DIM
from craft_data.collection_store import CollectionStore, collection_status
from craft_data.contexts import load_contexts
from craft_data.features import (
    ACTION,
    DONE,
    EPISODE_IN_META,
    META_EPISODE_INDEX,
    OBS_GOAL,
    OBS_STATE,
    REWARD,
    SUCCESS,
    VARIATION_INDEX,
)
from craft_data.lerobot_io import collection_features
from pipelines.rl.belief_updates import MetaEpisodeBuffer
from pipelines.rl.rollout import Rollout

EXPERIENCE = "experience"


class Experience:
    """``RUN/experience/``: every training meta-episode as LeRobot data (``craft pretrain``
    reads it as is). Committed with each checkpoint; the commit before stays, so a kill between
    the two rolls the data back to what the checkpoint saw."""

    def __init__(self, store: CollectionStore) -> None:
        self.store = store

    @classmethod
    def open(cls, run: Path, settings: dict, meta_episodes: int) -> Experience:
        """Create, or roll back to ``meta_episodes`` (the checkpoint's count) and reopen."""
        root, repo_id = run / EXPERIENCE, f"local/{run.name}-experience"
        commit_every = 1 << 62  # commits come with checkpoints only
        if not root.exists():
            features = collection_features(STATE_DIM, ACTION_DIM, record_actions=True,
                                           noise_column=False)
            return cls(CollectionStore.create(root, repo_id, features, settings,
                                              commit_every, keep_commits=2))
        status = collection_status(root)
        if status is not None and status.complete:
            store = CollectionStore.reopen(root, repo_id, commit_every, settings,
                                           keep_commits=2)
        else:
            store = CollectionStore.recover(root, repo_id, commit_every, upto=meta_episodes,
                                            keep_commits=2)
        if store.written != meta_episodes:
            raise ValueError(f"{root} holds {store.written} meta-episodes, the checkpoint "
                             f"expects {meta_episodes}: it cannot be resumed consistently")
        return cls(store)

    def append(self, rollout: Rollout, episodes_per_meta: int) -> None:
        T, N = rollout.rewards.shape
        H = T // episodes_per_meta
        done = np.zeros(H, bool)
        done[-1] = True
        for k in range(N):
            index = self.store.written
            episodes = []
            for e in range(episodes_per_meta):
                f = slice(e * H, (e + 1) * H)
                episodes.append({
                    OBS_STATE: rollout.states[f, k],
                    OBS_GOAL: rollout.goals[f, k], ACTION: rollout.executed[f, k],
                    REWARD: rollout.rewards[f, k], DONE: done,
                    SUCCESS: rollout.success[f, k],
                    VARIATION_INDEX: np.full(H, rollout.variations[k], np.int64),
                    META_EPISODE_INDEX: np.full(H, index, np.int64),
                    EPISODE_IN_META: np.full(H, e, np.int64)})
            self.store.append(index, rollout.tasks[k], episodes, final=False)

    def commit(self, final: bool) -> int:
        if final:
            self.store.complete()
        else:
            self.store.commit()
        return self.store.written


def rebuild_buffer(buffer: MetaEpisodeBuffer, run: Path, meta_episodes: int,
                   with_actions: bool) -> None:
    """On resume: the buffer is the experience dataset's last ``capacity`` meta-episodes."""
    if meta_episodes == 0:
        return
    with_goals = buffer.data.goals is not None
    data = load_contexts([run / EXPERIENCE], with_actions=with_actions, with_goals=with_goals)
    first = max(0, data.num_contexts - buffer.capacity)
    for c in range(first, data.num_contexts):
        frames = slice(data.context_starts[c], data.context_starts[c] + data.context_lengths[c])
        buffer.add(data.states[frames], data.next_rewards[frames],
                   None if data.actions is None else data.actions[frames],
                   data.context_tasks[c], data.goals[frames] if with_goals else None)
