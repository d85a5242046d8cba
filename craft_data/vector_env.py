"""Meta-episodes of MetaWorld tasks in parallel processes, several environments per process.

Each environment runs ``episodes_per_meta`` (n_H) consecutive episodes of ``max_steps`` on one
task variation, drawn uniformly from the given tasks, then draws another (Bayes-adaptive
meta-episodes, the paper's Algorithm 1). Episodes have a fixed length, so every environment
reaches its episode and meta-episode ends at the same step: a rollout of one meta-episode is
exactly n_H x max_steps steps for all of them.

Observations are MetaWorld's 39-d observation with the goal zeroed, as in the datasets of
``craft collect``. The draws of environment k depend only on (seed, k), never on how the
environments are spread over worker processes. A meta-episode's end does not reset: the caller
starts the next one with ``reset()``, so that the random state saved between meta-episodes
(``rng_states``) resumes the same draws.

    venv = MetaVectorEnv(tasks, num_envs=10, workers=2, episodes_per_meta=10)
    obs = venv.reset()                       # (N, 39): new meta-episodes
    obs = venv.reset([Assignment(0, 3, seed=1), ...])   # or: chosen variations (evaluation)
    step = venv.step(actions)                # StepResult: next obs, reward, ends, success
    venv.close()

Stepping can be split into groups of environments whose steps overlap (``step_async`` a
group, ``step_wait`` for the oldest one sent): while one group steps in the workers, the caller
computes the next actions of another. :func:`pipelined_steps` runs a whole meta-episode so.

``RayVectorEnv`` is the same with Ray actors for workers (on the nodes of a cluster); both
transports serve the commands with one :class:`EnvServer`.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from craft_data.benchmarks import GOAL_SLICE, TaskVariations
from craft_data.rollout import scripted_action

SEED_STREAM = 7  # keeps the environments' draws apart from the collection's


@dataclass(frozen=True)
class Assignment:
    """A meta-episode chosen by the caller rather than drawn: ``tasks[task_index]``'s
    variation ``variation_index`` (its position in ``TaskVariations.variations``). With a
    ``seed``, the episodes' resets are drawn from it alone, so the meta-episode does not depend
    on which environment runs it; without, from the environment's own stream."""

    task_index: int
    variation_index: int
    seed: int | None = None


@dataclass
class StepResult:
    """What one step of every environment gave, arrays of leading size N."""

    obs: np.ndarray  # (N, 39): the state to act in next (a new episode's first after an
    # episode end; at a meta-episode end the state reached, the same as final_obs)
    reward: np.ndarray  # (N,) r_{t+1}
    success: np.ndarray  # (N,) bool, info["success"] of this step
    episode_end: np.ndarray  # (N,) bool: this step ended an episode
    meta_end: np.ndarray  # (N,) bool: ... and its meta-episode (a truncation)
    final_obs: np.ndarray  # (N, 39): the state this step reached (== obs unless an end)
    tasks: list[str]  # task of each environment's next state
    variations: np.ndarray  # (N,) variation index of each environment's next state
    goals: np.ndarray  # (N, 3) privileged goal of each next state: for records, never an input


class MetaEpisodeEnv:
    """One environment of :class:`MetaVectorEnv` (runs inside a worker process)."""

    def __init__(self, tasks: list[TaskVariations], index: int, episodes_per_meta: int,
                 max_steps: int, seed: int) -> None:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self.tasks, self.episodes_per_meta, self.max_steps = tasks, episodes_per_meta, max_steps
        self._classes = ALL_V3_ENVIRONMENTS
        self._envs: dict[str, object] = {}
        self.rng = np.random.default_rng(np.random.SeedSequence(seed,
                                                                spawn_key=(SEED_STREAM, index)))
        self.episode_rng = self.rng  # the resets' draws: the own stream, or an Assignment's
        self.env = None
        self.task = self.variation = None
        self.goal = np.zeros(3, np.float32)
        self._policies: dict[str, object] = {}  # scripted, per task: for step(None)
        self._raw_obs: np.ndarray | None = None  # the state to act in, goal slots as given

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        self._raw_obs = obs
        obs = np.asarray(obs, np.float32).copy()
        obs[GOAL_SLICE] = 0.0
        self._obs = obs  # the state to act in next (or, at a meta-episode's end, the last)
        return obs

    def _episode_reset(self) -> np.ndarray:
        self.t = 0
        obs, _ = self.env.reset(seed=int(self.episode_rng.integers(2**31)))
        self.goal = np.asarray(self.env._get_pos_goal(), np.float32)
        return self._observe(obs)

    def reset(self, assignment: Assignment | None = None) -> np.ndarray:
        """Start a meta-episode on a newly drawn task variation, or on ``assignment``'s."""
        if assignment is None:
            task = self.tasks[self.rng.integers(len(self.tasks))]
            self.variation = int(self.rng.integers(len(task.variations)))
            self.episode_rng = self.rng
        else:
            task = self.tasks[assignment.task_index]
            self.variation = assignment.variation_index
            self.episode_rng = (self.rng if assignment.seed is None
                                else np.random.default_rng(assignment.seed))
        self.task = task.name
        if task.name not in self._envs:
            self._envs[task.name] = self._classes[task.name]()
        self.env = self._envs[task.name]
        self.env.set_task(task.variations[self.variation])
        self.env.max_path_length = max(self.env.max_path_length, self.max_steps)
        self.variation += task.first_variation_index
        self.episode = 0
        return self._episode_reset()

    def scripted_action(self) -> np.ndarray:
        """MetaWorld's scripted policy of this task in the current state, shown the hidden
        goal (evaluation's upper bound: it runs here, where the goal is)."""
        from metaworld.policies import ENV_POLICY_MAP

        if self.task not in self._policies:
            self._policies[self.task] = ENV_POLICY_MAP[self.task]()
        return scripted_action(self._policies[self.task], self._raw_obs, self.goal)

    def step(self, action: np.ndarray | None):
        """One step with ``action``, or (None) with the task's scripted policy's."""
        if action is None:
            action = self.scripted_action()
        obs, reward, _terminated, _truncated, info = self.env.step(
            np.clip(action, -1.0, 1.0).astype(np.float32))
        self.t += 1
        final = self._observe(obs)
        episode_end = self.t >= self.max_steps
        meta_end = False
        next_obs = final
        if episode_end:
            self.episode += 1
            meta_end = self.episode >= self.episodes_per_meta
            if not meta_end:
                next_obs = self._episode_reset()
        return (next_obs, float(reward), bool(info["success"]), episode_end, meta_end, final,
                self.task, self.variation, self.goal)

    def play_scripted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rest of the meta-episode, every step by the task's scripted policy (as
        ``step(None)``): (states acted in (T, S), rewards (T,), success (T,))."""
        steps = (self.episodes_per_meta - self.episode) * self.max_steps - self.t
        states = np.empty((steps, self._obs.shape[0]), np.float32)
        rewards, success = np.empty(steps, np.float32), np.empty(steps, bool)
        for k in range(steps):
            states[k] = self._obs
            _, rewards[k], success[k], *_ = self.step(None)
        return states, rewards, success


@dataclass
class WorkerError:
    """What a worker sends instead of a reply when a command raised."""

    traceback: str


def _serve(envs: list[MetaEpisodeEnv], command: str, payload):
    """The reply of ``envs`` to one command (``payload``: one item per environment)."""
    if command == "reset":
        assignments = payload or [None] * len(envs)
        return [(e.reset(a), e.task, e.variation, e.goal)
                for e, a in zip(envs, assignments, strict=True)]
    if command == "step":  # payload: (positions of the environments to step, their actions)
        positions, actions = payload
        return [envs[p].step(a) for p, a in zip(positions, actions, strict=True)]
    if command == "play_scripted":
        return [e.play_scripted() for e in envs]
    if command == "get_rng":
        return [e.rng.bit_generator.state for e in envs]
    if command == "set_rng":
        for e, state in zip(envs, payload, strict=True):
            e.rng.bit_generator.state = state
        return None
    raise ValueError(f"unknown environment command {command!r}")


class EnvServer:
    """One worker's environments and the commands they answer, whatever carries the commands:
    a pipe to a local process (:class:`MetaVectorEnv`) or a Ray actor (:class:`RayVectorEnv`)."""

    def __init__(self, tasks: list[TaskVariations], indices: list[int], episodes_per_meta: int,
                 max_steps: int, seed: int) -> None:
        warnings.simplefilter("ignore", UserWarning)
        self.envs = [MetaEpisodeEnv(tasks, i, episodes_per_meta, max_steps, seed)
                     for i in indices]

    def call(self, command: str, payload):
        """The reply, or a :class:`WorkerError` that the caller raises."""
        try:
            return _serve(self.envs, command, payload)
        except Exception:  # noqa: BLE001 - reported to the caller, which raises
            return WorkerError(traceback.format_exc())


def _worker(pipe, tasks, indices, episodes_per_meta, max_steps, seed) -> None:
    try:
        server = EnvServer(tasks, indices, episodes_per_meta, max_steps, seed)
        while True:
            try:
                command, payload = pipe.recv()
            except (EOFError, KeyboardInterrupt):
                break
            if command == "close":
                break
            pipe.send(server.call(command, payload))
    finally:
        pipe.close()


def _raise_errors(replies: list) -> list:
    for reply in replies:
        if isinstance(reply, WorkerError):
            raise RuntimeError(f"an environment worker failed:\n{reply.traceback}")
    return replies


class MetaVectorEnv:
    """``num_envs`` meta-episode environments over ``workers`` processes, stepped in lockstep."""

    def __init__(self, tasks: list[TaskVariations], num_envs: int, workers: int,
                 episodes_per_meta: int, max_steps: int = 500, seed: int = 0) -> None:
        if num_envs < 1 or workers < 1:
            raise ValueError(f"num_envs and workers must be >= 1, got {num_envs}, {workers}")
        if not tasks:
            raise ValueError("MetaVectorEnv needs at least one task")
        self.num_envs = num_envs
        self.max_steps, self.episodes_per_meta = max_steps, episodes_per_meta
        workers = min(workers, num_envs)
        self._slices = [list(range(num_envs))[w::workers] for w in range(workers)]
        self._places = {i: (w, p) for w, indices in enumerate(self._slices)
                        for p, i in enumerate(indices)}  # env: (its worker, place there)
        self._pending: deque[tuple[np.ndarray, list[list[int]], object]] = deque()
        self._launch(list(tasks), episodes_per_meta, max_steps, seed)
        self.tasks = [""] * num_envs
        self.variations = np.zeros(num_envs, np.int64)
        self.goals = np.zeros((num_envs, 3), np.float32)  # privileged: records only
        self._task_sizes = [len(t.variations) for t in tasks]

    # -- the transport: local processes over pipes (RayVectorEnv: actors) -------------------

    def _launch(self, tasks: list[TaskVariations], episodes_per_meta: int, max_steps: int,
                seed: int) -> None:
        context = mp.get_context("spawn")
        self._pipes, self._procs = [], []
        for indices in self._slices:
            parent, child = context.Pipe()
            proc = context.Process(target=_worker, daemon=True, args=(
                child, tasks, indices, episodes_per_meta, max_steps, seed))
            proc.start()
            child.close()
            self._pipes.append(parent)
            self._procs.append(proc)

    def _send(self, command: str, payloads: dict[int, object]) -> object:
        """Send ``command`` to the workers ``payloads`` names (worker index: its payload) and
        return what :meth:`_receive` needs for their replies. A worker answers its commands in
        the order sent, so several may be in flight."""
        for w, payload in payloads.items():
            self._pipes[w].send((command, payload))
        return list(payloads)

    def _receive(self, sent: object) -> list:
        return _raise_errors([self._pipes[w].recv() for w in sent])

    def _request(self, command: str, payloads: list) -> list:
        """Send ``command`` to every worker (``payloads``: one each), then gather the replies:
        the workers run it at the same time."""
        return self._receive(self._send(command, dict(enumerate(payloads))))

    def close(self) -> None:
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()

    # -- the environments -------------------------------------------------------------------

    def _gather(self, replies) -> list:
        out = [None] * self.num_envs
        for indices, reply in zip(self._slices, replies, strict=True):
            for i, item in zip(indices, reply, strict=True):
                out[i] = item
        return out

    def reset(self, assignments: list[Assignment] | None = None) -> np.ndarray:
        """New meta-episodes: drawn at random, or one ``Assignment`` per environment."""
        self._check_idle("reset")
        if assignments is not None:
            self._check(assignments)
        items = self._gather(self._request("reset", [
            None if assignments is None else [assignments[i] for i in indices]
            for indices in self._slices]))
        self.tasks = [t for _, t, _, _ in items]
        self.variations = np.array([v for _, _, v, _ in items])
        self.goals = np.stack([g for _, _, _, g in items])
        return np.stack([o for o, _, _, _ in items])

    def discard_pending(self) -> None:
        """Receive and drop the steps sent and not yet received."""
        while self._pending:
            try:
                self.step_wait()
            except RuntimeError:
                pass

    def _check_idle(self, what: str) -> None:
        if self._pending:
            raise RuntimeError(f"{what} with {len(self._pending)} steps sent and not received")

    def _check(self, assignments: list[Assignment]) -> None:
        if len(assignments) != self.num_envs:
            raise ValueError(f"reset needs one assignment per environment ({self.num_envs}), "
                             f"got {len(assignments)}")
        for a in assignments:
            if not (0 <= a.task_index < len(self._task_sizes)
                    and 0 <= a.variation_index < self._task_sizes[a.task_index]):
                raise ValueError(f"{a} is outside the {len(self._task_sizes)} tasks and their "
                                 "variations")

    def step(self, actions: np.ndarray | None) -> StepResult:
        """Every environment steps with its row of ``actions`` (N, 4); None: with its task's
        MetaWorld scripted policy, shown the hidden goal, run beside the environment in its
        worker (no round trip of the goal, and the policies run in parallel)."""
        self.step_async(actions)
        return self.step_wait()

    def step_async(self, actions: np.ndarray | None, envs: Sequence[int] | None = None) -> None:
        """Send a step of the environments ``envs`` (all by default) with ``actions``
        (len(envs), 4), or None as in :meth:`step`, without waiting for it. Steps of other
        groups may be sent before this one is received."""
        envs = np.arange(self.num_envs) if envs is None else np.asarray(envs, np.int64)
        if actions is not None:
            actions = np.asarray(actions, np.float32)
            if actions.shape[0] != len(envs):
                raise ValueError(f"step_async got {actions.shape[0]} actions for "
                                 f"{len(envs)} environments")
        rows: list[list[int]] = [[] for _ in self._slices]  # per worker: rows of envs
        for row, i in enumerate(envs):
            rows[self._places[int(i)][0]].append(row)
        payloads = {w: ([self._places[int(envs[r])][1] for r in rs],
                        [None] * len(rs) if actions is None else actions[rs])
                    for w, rs in enumerate(rows) if rs}
        self._pending.append((envs, rows, self._send("step", payloads)))

    def step_wait(self) -> StepResult:
        """The result of the oldest step sent by :meth:`step_async` and not yet received,
        arrays in the order of its ``envs``."""
        if not self._pending:
            raise RuntimeError("step_wait without a step sent")
        envs, rows, sent = self._pending.popleft()
        items = [None] * len(envs)
        for rs, reply in zip([rs for rs in rows if rs], self._receive(sent), strict=True):
            for r, item in zip(rs, reply, strict=True):
                items[r] = item
        (obs, reward, success, episode_end, meta_end, final, tasks, variations,
         goals) = zip(*items, strict=True)
        variations, goals = np.array(variations), np.stack(goals)
        for k, i in enumerate(envs):
            self.tasks[i] = tasks[k]
        self.variations[envs], self.goals[envs] = variations, goals
        return StepResult(np.stack(obs), np.array(reward, np.float32), np.array(success),
                          np.array(episode_end), np.array(meta_end), np.stack(final),
                          list(tasks), variations, goals)

    def play_scripted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rest of every environment's meta-episode played by its task's scripted policy
        in its worker, as ``step(None)`` would, in one round trip: (states acted in
        (T, N, S), rewards (T, N), success (T, N)). For reference agents that need nothing
        from the caller between steps."""
        self._check_idle("play_scripted")
        items = self._gather(self._request("play_scripted", [None] * len(self._slices)))
        states, rewards, success = (np.stack(x, axis=1) for x in zip(*items, strict=True))
        return states, rewards, success

    def rng_states(self) -> list[dict]:
        """Each environment's random state, to resume its draws (between meta-episodes)."""
        self._check_idle("rng_states")
        return self._gather(self._request("get_rng", [None] * len(self._slices)))

    def set_rng_states(self, states: list[dict]) -> None:
        self._request("set_rng", [[states[i] for i in indices] for indices in self._slices])

    def __enter__(self) -> MetaVectorEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RayVectorEnv(MetaVectorEnv):
    """:class:`MetaVectorEnv` whose workers are Ray actors, spread over the nodes of the cluster
    this process is connected to (``pipelines.cluster.init_ray``), several environments each;
    the caller (the learner, the belief) stays where it is. The same draws as the local
    transport. Ray is imported here only, when one is built."""

    def _launch(self, tasks: list[TaskVariations], episodes_per_meta: int, max_steps: int,
                seed: int) -> None:
        import ray

        self._ray = ray
        # Ray's default actor resources (a CPU to be placed, none held): the training and the
        # evaluation environments of one run can live side by side on a small instance.
        server = ray.remote(EnvServer).options(scheduling_strategy="SPREAD", max_restarts=0)
        tasks_ref = ray.put(tasks)
        self._actors = [server.remote(tasks_ref, indices, episodes_per_meta, max_steps, seed)
                        for indices in self._slices]

    def _send(self, command: str, payloads: dict[int, object]) -> object:
        # an actor runs the calls of one caller in the order they were made
        return [self._actors[w].call.remote(command, payload) for w, payload in payloads.items()]

    def _receive(self, sent: object) -> list:
        try:
            replies = self._ray.get(sent)
        except self._ray.exceptions.RayActorError as e:
            raise RuntimeError(f"an environment worker failed:\n{e}") from None
        return _raise_errors(replies)

    def close(self) -> None:
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []


# -- pipelined stepping ---------------------------------------------------------------------------

def split_groups(num_envs: int, groups: int) -> list[np.ndarray]:
    """The environments in ``groups`` contiguous runs (fewer when there are fewer
    environments): with environment i in worker i mod W, each run spans the workers."""
    return np.array_split(np.arange(num_envs), max(1, min(groups, num_envs)))


def pipelined_steps(venv: MetaVectorEnv, steps: int, groups: list[np.ndarray],
                    obs: np.ndarray,
                    act: Callable[[int, int, np.ndarray], np.ndarray | None],
                    observe: Callable[[int, int, StepResult], None]) -> None:
    """``steps`` steps of every group of environments, the groups' steps overlapping.

    ``act(g, t, obs_g)`` gives group g's actions for its step t (as ``step`` takes them), from
    its states ``obs_g`` (len(groups[g]), S); ``observe(g, t, result)`` gets what the step gave.
    While the workers step one group, ``act`` and ``observe`` run for the next, so neither the
    environments nor the caller wait out the other's compute and the round trip between them
    (one group: lockstep, as ``step``). ``obs`` is every environment's first state.

        groups = split_groups(venv.num_envs, 2)
        pipelined_steps(venv, T, groups, venv.reset(), act, observe)
    """
    try:
        for g, envs in enumerate(groups):
            venv.step_async(act(g, 0, obs[envs]), envs)
        for t in range(steps):
            for g, envs in enumerate(groups):
                result = venv.step_wait()
                observe(g, t, result)
                if t + 1 < steps:
                    venv.step_async(act(g, t + 1, result.obs), envs)
    except BaseException:
        venv.discard_pending()  # the replies still due, so that the workers stay usable
        raise
