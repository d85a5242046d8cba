"""``craft pretrain`` under torchrun: 2 processes on the CPU (gloo), launched as a user would."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import REPO
from test_pretrain import weights

from craft_model import load_belief
from pipelines.distributed import weights_digest


def torchrun(*args: str, nproc: int = 2) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc-per-node N -m cli.main pretrain ...`` (a free port is
    found by the standalone rendezvous)."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc-per-node={nproc}", "-m", "cli.main", "pretrain", *map(str, args)]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, f"{result.stdout}\n{result.stderr}"
    return result


def tiny_args(data, run, steps: int) -> list[str]:
    return [data, "--out", run, "--steps", str(steps), "--batch-size", "2", "--context-len",
            "40", "--log-every", "2", "--checkpoint-every", "2", "--val-fraction", "0.5",
            "--device", "cpu", "--quiet", "--model", "d_model=32", "--model", "n_heads=2",
            "--model", "ffn_dim=64"]


def trainer_state(checkpoint) -> dict:
    return torch.load(checkpoint / "trainer_state.pt", weights_only=True)


def test_two_processes_train_one_model_and_resume(small_collection, tmp_path):
    run = tmp_path / "ddp"
    result = torchrun(*tiny_args(small_collection, run, steps=4))

    # (a) each rank digested its own weights at every checkpoint: they agree, and they are the
    # checkpoint's; each rank drew its own contexts (their samplers are in different states)
    last = run / "checkpoints" / "last"
    for checkpoint in sorted((run / "checkpoints").glob("step-*")):
        state = trainer_state(checkpoint)
        assert state["world_size"] == 2 and len(state["ranks"]) == 2
        digests = [r["weights_sha256"] for r in state["ranks"]]
        assert digests[0] == digests[1] == weights_digest(load_belief(checkpoint))
        assert state["ranks"][0]["numpy_rng"] != state["ranks"][1]["numpy_rng"]
    first, final = (trainer_state(run / "checkpoints" / f"step-000000{s}") for s in (2, 4))
    assert first["ranks"][0]["weights_sha256"] != final["ranks"][0]["weights_sha256"]

    # (b) rank 0 alone wrote: one line per logged step, one event file, one final message;
    # the checkpoint is a single-process run's (load_belief reads it as any other)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "loss" in x] == [2, 4]
    assert [x["step"] for x in lines if "val_loss" in x] == [2, 4]
    assert len(list((run / "tensorboard").iterdir())) == 1
    assert result.stdout.count("run in ") == 1
    config = json.loads((run / "config.json").read_text())
    assert config["world_size"] == 2 and config["batch_size"] == 2
    assert json.loads((run / "eval.json").read_text())["validation"]["loss"] > 0
    assert last.resolve().name == "step-0000004"
    assert sorted(p.name for p in last.iterdir()) == ["config.json", "model.safetensors",
                                                      "trainer_state.pt"]

    # (c) --resume: the run cut after its step-2 checkpoint (later files gone, as after a kill)
    # and resumed on 2 processes reaches exactly the uninterrupted run's weights
    cut = tmp_path / "cut"
    shutil.copytree(run, cut, symlinks=True)
    shutil.rmtree(cut / "checkpoints" / "step-0000004")
    (cut / "eval.json").unlink()
    (cut / "checkpoints" / "last").unlink()
    (cut / "checkpoints" / "last").symlink_to("step-0000002")
    torchrun(*tiny_args(small_collection, cut, steps=4), "--resume")
    a, b = weights(run), weights(cut)
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    resumed = [json.loads(x) for x in (cut / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in resumed if "loss" in x] == [2, 4]
    assert resumed[-1] == lines[-1]  # the same validation of the same weights

    # resuming on another number of processes would change the batch: refused, one line
    single = subprocess.run([sys.executable, "-m", "cli.main", "pretrain",
                             *map(str, tiny_args(small_collection, cut, steps=6)), "--resume"],
                            cwd=REPO, capture_output=True, text=True)
    assert single.returncode == 2
    assert "trained by 2 process(es), not 1" in single.stderr
    assert "torchrun --nproc-per-node 2" in single.stderr


def test_ranks_from_environment(monkeypatch):
    from pipelines.distributed import Ranks

    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    alone = Ranks.from_env()
    assert not alone.distributed and alone.main
    # alone, nothing changes: the sampler is seeded by the seed alone, as before torchrun
    assert alone.numpy_rng(3).random() == np.random.default_rng(3).random()
    assert alone.device(torch.device("cuda", 1)) == torch.device("cuda", 1)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    second = Ranks.from_env()
    assert second.distributed and not second.main
    assert second.numpy_rng(3).random() != Ranks(2, 0, 0).numpy_rng(3).random()
    assert second.device(torch.device("cpu")) == torch.device("cpu")
    with pytest.raises(ValueError, match="under torchrun pass --device cuda"):
        second.device(torch.device("cuda", 1))
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="RANK 2 and WORLD_SIZE 2"):
        Ranks.from_env()
