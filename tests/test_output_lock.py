"""One writer per output: a second writer is refused naming the first, a lock dies with its
process, and an OUT that cannot be created is one line before anything is written."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, invoke_craft

from pipelines.info import dataset_info
from pipelines.output_lock import lock_path, output_lock

# a tiny collection: the first writer is frozen (SIGSTOP) while it holds the lock, so the
# refusal does not race the collection's end
FLAGS = ["--benchmark", "reach-v3", "--split", "train", "--variations", "2",
         "--episodes-per-meta", "2", "--max-steps", "30", "--workers", "1", "--seed", "5",
         "--quiet"]


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cli.main", *args], cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def wait_until(condition, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, f"ended too soon: {proc.stderr.read()}"
        assert time.monotonic() < deadline
        time.sleep(0.005)


def holds_lock(out: Path) -> bool:
    path = lock_path(out)
    return path.exists() and path.read_text().startswith("pid ")


def test_second_collect_is_refused_and_kill_9_then_resume_works(tmp_path):
    out = tmp_path / "ds"
    first = start("collect", str(out), *FLAGS)
    try:
        wait_until(lambda: out.exists() and holds_lock(out), first)
        os.kill(first.pid, signal.SIGSTOP)  # holding the lock, mid-collection

        second = invoke_craft("collect", out, *FLAGS, "--resume")  # this process: the second
        assert second.exit_code == 2
        lines = second.output.strip().splitlines()
        assert len(lines) == 1, second.output
        assert f"{out} is being written by another process (pid {first.pid}: craft collect" \
            in lines[0]

        os.kill(first.pid, signal.SIGKILL)  # the kernel drops its lock with it
        first.wait()
        assert lock_path(out).exists()  # the file stays behind, unlocked
        resumed = invoke_craft("collect", out, *FLAGS, "--resume")
        assert resumed.exit_code == 0, resumed.output
    finally:
        with contextlib.suppress(ProcessLookupError):  # its orphaned workers, if any
            os.killpg(first.pid, signal.SIGKILL)
    assert dataset_info(out)["episodes"] == 4
    assert not lock_path(out).exists()  # a clean exit removes it


HOLD = ("import sys, time\nfrom pipelines.output_lock import output_lock\n"
        "with output_lock(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(600)\n")


@contextlib.contextmanager
def held_by_another_process(out: Path):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_pretrain_finetune_evaluate_and_import_are_refused_while_another_writes(
        small_collection, tmp_path):
    out = tmp_path / "run"
    mcap = tmp_path / "in.mcap"
    mcap.write_bytes(b"")
    commands = {
        "pretrain": ["pretrain", small_collection, "--out", out, "--steps", "1"],
        "finetune": ["finetune", "--out", out, "--belief", "none", "--benchmark", "reach-v3",
                     "--frames", "10", "--num-envs", "1", "--episodes-per-meta", "1",
                     "--max-steps", "10"],
        "evaluate": ["evaluate", "--agent", "random", "--benchmark", "reach-v3",
                     "--variations", "1", "--episodes-per-meta", "1", "--max-steps", "5",
                     "--out", out],
        "collect": ["collect", out, *FLAGS],
        "import-mcap": ["import-mcap", mcap, out, "--state-topic", "/s", "--state-field", "x",
                        "--reward-topic", "/r", "--reward-field", "v"],
    }
    with held_by_another_process(out) as holder:
        for name, args in commands.items():
            result = invoke_craft(*args)
            assert result.exit_code == 2, (name, result.output)
            assert f"being written by another process (pid {holder.pid}" in result.output, name
    assert not out.exists()


def test_the_lock_dies_with_its_process(tmp_path):
    out = tmp_path / "run"
    with held_by_another_process(out) as holder:
        with pytest.raises(ValueError, match=f"pid {holder.pid}"), output_lock(out):
            pass
        holder.send_signal(signal.SIGKILL)
        holder.wait()
        with output_lock(out):  # no stale lock: the kernel released it
            assert lock_path(out).exists()
    assert not lock_path(out).exists()


def test_an_out_that_cannot_be_created_is_one_line_and_nothing_is_written(
        small_collection, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory\n")
    before = sorted(tmp_path.rglob("*"))
    for args in (["pretrain", small_collection, "--out", blocker / "runs" / "pre"],
                 ["collect", blocker / "ds", *FLAGS]):
        result = invoke_craft(*args)
        assert result.exit_code == 2, result.output
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and "cannot create" in lines[0] and str(blocker) in lines[0]
        assert "not a directory" in lines[0]
    assert sorted(tmp_path.rglob("*")) == before


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="needs Linux's sysfs")
def test_a_read_only_place_is_one_line(small_collection):
    # sysfs refuses new files even to root (tests run as root, where chmod stops nothing)
    result = invoke_craft("pretrain", small_collection, "--out", "/sys/craft-no-such-run")
    assert result.exit_code == 2
    assert result.output.strip().startswith("error: cannot create /sys/craft-no-such-run")
    assert "read-only place" in result.output
