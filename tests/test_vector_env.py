"""Meta-episodes stepped in parallel worker processes on real MetaWorld environments."""

from __future__ import annotations

import numpy as np
import pytest

from craft_data.benchmarks import load_benchmark
from craft_data.vector_env import MetaVectorEnv, pipelined_steps, split_groups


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


STEP_FIELDS = ("obs", "reward", "success", "episode_end", "meta_end", "final_obs", "tasks",
               "variations", "goals")


def lockstep_trace(venv: MetaVectorEnv, actions: np.ndarray) -> list[dict]:
    """Each step's results, every environment at once (``step``)."""
    venv.reset()
    trace = []
    for a in actions:
        step = venv.step(a)
        trace.append({f: np.asarray(getattr(step, f)) for f in STEP_FIELDS})
    return trace


def pipelined_trace(venv: MetaVectorEnv, actions: np.ndarray, groups: int) -> list[dict]:
    """The same with ``pipelined_steps`` over ``groups`` groups, put back in env order, and
    the order in which the groups acted and were observed."""
    obs = venv.reset()
    split = split_groups(venv.num_envs, groups)
    trace = [{f: [None] * venv.num_envs for f in STEP_FIELDS} for _ in actions]
    calls = []

    def act(g, t, group_obs):
        calls.append(("act", g, t))
        expected = obs[split[g]] if t == 0 else [trace[t - 1]["obs"][i] for i in split[g]]
        assert np.array_equal(group_obs, np.stack(expected))  # the states its last step gave
        return actions[t][split[g]]

    def observe(g, t, step):
        calls.append(("observe", g, t))
        for f in STEP_FIELDS:
            for k, i in enumerate(split[g]):
                trace[t][f][i] = getattr(step, f)[k]

    pipelined_steps(venv, len(actions), split, obs, act, observe)
    return [{f: np.asarray(v) for f, v in row.items()} for row in trace], calls


@pytest.mark.parametrize("groups", [2, 3])
def test_groups_stepped_apart_give_the_lockstep_results(tasks, groups):
    actions = np.random.default_rng(0).uniform(-1, 1, (14, 3, 4)).astype(np.float32)
    kwargs = dict(num_envs=3, workers=2, episodes_per_meta=2, max_steps=7, seed=3)
    with MetaVectorEnv(tasks, **kwargs) as venv:
        expected = lockstep_trace(venv, actions)
        goals = venv.goals.copy()
    with MetaVectorEnv(tasks, **kwargs) as venv:
        got, calls = pipelined_trace(venv, actions, groups)
        assert np.array_equal(venv.goals, goals)  # the env's own record of each env's state
    for a, b in zip(got, expected, strict=True):
        for f in STEP_FIELDS:
            assert np.array_equal(a[f], b[f]), f
    # group g acts for step t+1 as soon as its step t is observed, before the next group's
    # step t is received: while one group steps, the caller works on the other
    assert calls[:groups] == [("act", g, 0) for g in range(groups)]
    assert calls[groups:groups + 3] == [("observe", 0, 0), ("act", 0, 1), ("observe", 1, 0)]
    assert len(calls) == 2 * 14 * groups and calls[-1] == ("observe", groups - 1, 13)


def test_steps_sent_apart_are_received_in_order_and_checked(tasks):
    with MetaVectorEnv(tasks, num_envs=3, workers=2, episodes_per_meta=1, max_steps=4) as venv:
        venv.reset()
        with pytest.raises(RuntimeError, match="without a step sent"):
            venv.step_wait()
        with pytest.raises(ValueError, match="2 actions for 1 environments"):
            venv.step_async(np.zeros((2, 4)), [0])
        venv.step_async(np.zeros((1, 4)), [2])
        venv.step_async(np.zeros((2, 4)), [1, 0])
        with pytest.raises(RuntimeError, match="reset with 2 steps sent"):
            venv.reset()
        assert venv.step_wait().obs.shape == (1, 39)
        assert venv.step_wait().obs.shape == (2, 39)

        def act(g, t, group_obs):  # fails in the middle of a meta-episode
            if t == 2:
                raise KeyboardInterrupt
            return np.zeros((len(group_obs), 4))

        with pytest.raises(KeyboardInterrupt):
            pipelined_steps(venv, 4, split_groups(3, 2), venv.reset(), act,
                            lambda g, t, step: None)
        # the replies still due were taken: the workers answer the next command
        assert venv.reset().shape == (3, 39)
        assert venv.step(np.zeros((3, 4))).obs.shape == (3, 39)
