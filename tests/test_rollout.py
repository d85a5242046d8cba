"""Scripted meta-episodes on the real MetaWorld environments."""

from __future__ import annotations

import numpy as np
import pytest

from craft_data.benchmarks import load_benchmark
from craft_data.rollout import MetaEpisodeSpec, run_meta_episode


def spec_for(task, variation=0, meta=0, **kw) -> MetaEpisodeSpec:
    defaults = dict(index=0, task_name=task.name, variation_index=variation, meta_episode=meta,
                    task=task.variations[variation], episodes=1, max_steps=500, noise=0.0,
                    policy="scripted", seed=0)
    return MetaEpisodeSpec(**{**defaults, **kw})


@pytest.fixture(scope="module")
def ml10():
    return load_benchmark("ML10", "all", 2, 0)


def test_ml10_has_its_15_tasks_and_splits(ml10):
    assert [t.name for t in ml10 if t.split == "train"] == [
        "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "sweep-v3",
        "basketball-v3"]
    assert [t.name for t in ml10 if t.split == "test"] == [
        "drawer-open-v3", "door-close-v3", "shelf-place-v3", "sweep-into-v3", "lever-pull-v3"]
    assert all(len(t.variations) == 2 for t in ml10)


def test_scripted_policy_with_the_true_goal_solves_every_ml10_task(ml10):
    # 150 steps of the 500: each of these scripted policies first succeeds by step 105
    failed = [t.name for t in ml10
              if not run_meta_episode(spec_for(t, max_steps=150))["next.success"].any()]
    assert failed == []


def test_a_meta_episode_depends_only_on_its_spec(ml10):
    reach, push = ml10[0], ml10[1]
    first = run_meta_episode(spec_for(reach, 1, episodes=2, max_steps=50, noise=0.3))
    run_meta_episode(spec_for(push, 0, max_steps=50))  # the cached env is used in between
    again = run_meta_episode(spec_for(reach, 1, episodes=2, max_steps=50, noise=0.3))
    for key in first:
        assert np.array_equal(first[key], again[key]), key
    other_seed = run_meta_episode(spec_for(reach, 1, episodes=2, max_steps=50, noise=0.3, seed=1))
    assert not np.array_equal(first["action"], other_seed["action"])


def test_variations_differ_in_their_hidden_goal(ml10):
    goals = [run_meta_episode(spec_for(ml10[0], v, max_steps=5))["observation.goal"][0]
             for v in range(2)]
    assert np.linalg.norm(goals[0] - goals[1]) > 1e-3
