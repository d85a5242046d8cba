"""Shared fixtures: small real collections made once per test session."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


# The files that take longest (20-100 s each on 2 cores), slowest first. `make test` hands whole
# files to two pytest-xdist workers in collection order; a slow file handed out last would run
# alone at the end.
SLOW_FILES = ("test_ray.py", "test_resume.py", "test_relabel.py", "test_evaluate.py",
              "test_collect.py", "test_plot.py", "test_finetune.py", "test_distributed.py",
              "test_oracle.py", "test_belief_model.py", "test_rollout.py")


def pytest_collection_modifyitems(items: list) -> None:
    """The files of ``SLOW_FILES`` first, in its order; every other file after them, as
    collected. Tests inside a file keep their order."""
    def rank(item) -> int:
        name = item.path.name
        return SLOW_FILES.index(name) if name in SLOW_FILES else len(SLOW_FILES)
    items.sort(key=rank)  # stable


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models run fastest on one thread, and then do not fight other processes for cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_sizes(model: str) -> dict:
    """Belief sizes small enough for a test to train in well under a second on a CPU."""
    if model in ("gru", "varibad"):
        return dict(hidden_size=16, state_embed_dim=8, reward_embed_dim=4)
    return dict(d_model=16, n_heads=2, ffn_dim=32, state_embed_dim=8, reward_embed_dim=4)


def run_craft(*args: str, check: bool = True, **kwargs) -> subprocess.CompletedProcess:
    """The real ``craft`` command in a fresh process (exit codes, kills, spawn workers)."""
    result = subprocess.run([sys.executable, "-m", "cli.main", *map(str, args)], cwd=REPO,
                            capture_output=True, text=True, **kwargs)
    if check and result.returncode != 0:
        raise AssertionError(f"craft {' '.join(map(str, args))} exited {result.returncode}:\n"
                             f"{result.stdout}\n{result.stderr}")
    return result


@contextlib.contextmanager
def craft_killed_when(args: list, out: Path, ready: Callable[[Path], bool],
                      timeout_s: float = 120.0) -> Iterator[None]:
    """``craft ARGS`` in a fresh process, killed with SIGKILL (the main process only: its
    workers are orphaned, as after a real kill) once ``ready(out)``, and failing if it ended
    before (a kill that never landed tests nothing); the body runs after the kill (a
    ``--resume``, say), then any orphaned worker is killed too."""
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", *map(str, args)], cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + timeout_s
        while not ready(out):
            assert proc.poll() is None, f"finished before the kill: {proc.stderr.read()}"
            assert time.monotonic() < deadline
            time.sleep(0.002)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        yield
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)


def invoke_craft(*args: str):
    """The ``craft`` app in this process (fast): exit code, stdout and stderr apart."""
    from typer.testing import CliRunner

    from cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


# 2 tasks x 1 variation x 1 meta-episode x 2 episodes of 40 steps: the small collection.
SMALL = dict(benchmark="reach-v3,push-v3", split="train", variations=1, meta_episodes=1,
             episodes_per_meta=2, max_steps=40, seed=0)


@pytest.fixture(scope="session")
def small_collection(tmp_path_factory) -> Path:
    from pipelines.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("collections") / "small"
    collect(CollectConfig(out=out, workers=2, **SMALL), show_progress=False)
    return out


@pytest.fixture(scope="session")
def reach4(tmp_path_factory) -> Path:
    """4 variations of reach-v3, 2 episodes of 30 steps each: enough for a held-out split that
    the probes can score."""
    from pipelines.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("collections") / "reach4"
    collect(CollectConfig(out=out, benchmark="reach-v3", split="train", variations=4,
                          meta_episodes=1, episodes_per_meta=2, max_steps=30, workers=1),
            show_progress=False)
    return out
