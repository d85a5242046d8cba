"""Meta-episodes stepped in parallel worker processes on real MetaWorld environments."""

from __future__ import annotations

import numpy as np
import pytest

from craft_data.benchmarks import load_benchmark
from craft_data.vector_env import MetaVectorEnv


@pytest.fixture(scope="module")
def tasks():
    return [*load_benchmark("reach-v3", "train", 5, 0), *load_benchmark("push-v3", "train", 5, 0)]


def run(tasks, workers, steps=24, seed=0):
    rng = np.random.default_rng(0)
    with MetaVectorEnv(tasks, num_envs=3, workers=workers, episodes_per_meta=2, max_steps=6,
                       seed=seed) as venv:
        trace = [(venv.reset(), list(venv.tasks))]
        for _ in range(steps):
            step = venv.step(rng.uniform(-1, 1, (3, 4)))
            trace.append((step.obs, step.tasks, step.reward, step.episode_end, step.meta_end,
                          step.final_obs))
            if step.meta_end.all():
                trace.append((venv.reset(), list(venv.tasks)))
    return trace


def test_meta_episode_structure(tasks):
    trace = run(tasks, workers=2)
    steps = [t for t in trace if len(t) == 6]
    ends = np.array([t[3] for t in steps])  # (steps, N)
    metas = np.array([t[4] for t in steps])
    # every environment: an episode end each 6 steps, a meta-episode end each 12
    assert np.all(ends[5::6]) and ends.sum() == 3 * 4
    assert np.all(metas[11::12]) and metas.sum() == 3 * 2
    for t in trace:
        assert t[0].shape == (3, 39) and np.all(t[0][:, 36:39] == 0)
    # the task stays for a whole meta-episode, and is one of those given
    names = [t[1] for t in trace]
    assert all(n in ("reach-v3", "push-v3") for row in names for n in row)
    for k in range(3):
        assert len({names[s][k] for s in range(0, 13)}) == 1
    # at an episode end the next obs is a new episode's first; final_obs is where it arrived
    assert not np.allclose(steps[5][0], steps[5][5])
    # at a meta-episode end nothing resets until asked
    assert np.array_equal(steps[11][0], steps[11][5])


def test_rng_states_resume_the_draws(tasks):
    with MetaVectorEnv(tasks, num_envs=2, workers=2, episodes_per_meta=1, max_steps=2) as venv:
        venv.reset()
        saved = venv.rng_states()
        first = (venv.reset(), list(venv.tasks))
        venv.set_rng_states(saved)
        again = (venv.reset(), list(venv.tasks))
    assert np.array_equal(first[0], again[0]) and first[1] == again[1]


def test_draws_do_not_depend_on_the_worker_count(tasks):
    one, two = run(tasks, workers=1), run(tasks, workers=3)
    for a, b in zip(one, two, strict=True):
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(np.asarray(x), np.asarray(y))
    other = run(tasks, workers=1, seed=1)
    assert not all(np.array_equal(a[0], b[0]) for a, b in zip(one, other, strict=True))


def test_goals_are_reported_beside_the_goal_free_observation(tasks):
    with MetaVectorEnv(tasks, num_envs=2, workers=1, episodes_per_meta=2, max_steps=3) as venv:
        obs = venv.reset()
        goals = [venv.goals.copy()]
        for _ in range(6):
            step = venv.step(np.zeros((2, 4)))
            goals.append(step.goals.copy())
    assert np.all(obs[:, 36:39] == 0)
    goals = np.stack(goals)  # (steps, N, 3): the variation's goal, for records only
    assert np.all(np.abs(goals).sum(-1) > 0)
    assert np.allclose(goals, goals[:1])  # one variation per meta-episode
