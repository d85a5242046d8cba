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
def tasks():
    """reach-v3 and push-v3, 2 variations each. ML-10's 15 tasks, their splits and the scripted
    policies' success on each are tested on the evaluation's ML-10 (``test_evaluate.py``)."""
    return (*load_benchmark("reach-v3", "train", 2, 0), *load_benchmark("push-v3", "train", 2, 0))


def test_a_meta_episode_depends_only_on_its_spec(tasks):
    reach, push = tasks
    first = run_meta_episode(spec_for(reach, 1, episodes=2, max_steps=50, noise=0.3))
    run_meta_episode(spec_for(push, 0, max_steps=50))  # the cached env is used in between
    again = run_meta_episode(spec_for(reach, 1, episodes=2, max_steps=50, noise=0.3))
    for key in first:
        assert np.array_equal(first[key], again[key]), key
    other_seed = run_meta_episode(spec_for(reach, 1, episodes=2, max_steps=50, noise=0.3, seed=1))
    assert not np.array_equal(first["action"], other_seed["action"])


def test_variations_differ_in_their_hidden_goal(tasks):
    goals = [run_meta_episode(spec_for(tasks[0], v, max_steps=5))["observation.goal"][0]
             for v in range(2)]
    assert np.linalg.norm(goals[0] - goals[1]) > 1e-3
