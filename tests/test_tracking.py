"""--wandb: Weights & Biases gets what TensorBoard gets, under the same names and steps, with
the run's config.json as its config; tested in W&B's own offline mode."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import pytest
from conftest import invoke_craft, tiny_sizes


@pytest.fixture
def wandb_offline(tmp_path, monkeypatch) -> Path:
    pytest.importorskip("wandb")  # the extra tracking (the test extra brings it)
    directory = tmp_path / "wandb-dir"
    directory.mkdir()
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(directory))
    monkeypatch.setenv("WANDB_SILENT", "true")
    return directory


def wandb_records(directory: Path) -> list:
    """The records of the one offline run under ``directory``, read from its ``.wandb`` file:
    W&B's 7-byte header, then the LevelDB log format (32 KiB blocks of checksummed chunks),
    each record a protobuf ``Record``. (W&B 0.31 ships no Python reader of its own files.)

    Read once W&B's service has stopped: in one CI run a short run's history was not yet in
    its file after ``finish`` had returned; ``teardown`` waits for the service to stop, and
    with it to close the files it writes."""
    import wandb
    from wandb.proto import wandb_internal_pb2

    wandb.teardown()

    (path,) = directory.glob("wandb/offline-run-*/run-*.wandb")
    data = path.read_bytes()
    assert data[:4] == b":W&B"
    block, pos, pending, records = 32768, 7, b"", []
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a chunk header
            pos += block - pos % block
            continue
        _checksum, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        pending += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a full record, or the last chunk of one
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            records.append(record)
            pending = b""
    return records


def wandb_history(records: list) -> dict[tuple[str, int], float]:
    """(name, global_step) -> value of every metric the run logged."""
    logged = {}
    for r in records:
        if r.WhichOneof("record_type") == "history":
            row = {i.key or "/".join(i.nested_key): json.loads(i.value_json)
                   for i in r.history.item}
            for key, value in row.items():
                if not key.startswith("_") and key != "global_step":
                    logged[key, int(row["global_step"])] = value
    return logged


def wandb_config(records: list) -> dict:
    (run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    return {u.key: json.loads(u.value_json) for u in run.config.update if u.key != "_wandb"}


def tensorboard_scalars(run: Path) -> dict[tuple[str, int], float]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    return {(tag, e.step): e.value for tag in events.Tags()["scalars"]
            for e in events.Scalars(tag)}


def assert_same_curves(run: Path, records: list) -> None:
    tb, wb = tensorboard_scalars(run), wandb_history(records)
    assert tb and set(tb) == set(wb)
    for key, value in tb.items():
        assert wb[key] == pytest.approx(value, rel=1e-6), key  # TensorBoard keeps float32


def test_pretrain_logs_to_wandb_what_tensorboard_gets(small_collection, tmp_path,
                                                      wandb_offline):
    from pipelines.pretrain import PretrainConfig, pretrain

    run = pretrain(PretrainConfig(datasets=[small_collection], out=tmp_path / "pre", steps=4,
                                  batch_size=2, log_every=2, checkpoint_every=2,
                                  model=tiny_sizes("craft"), wandb=True, show_progress=False))
    records = wandb_records(wandb_offline)
    assert_same_curves(run, records)
    assert {"train/loss", "val/loss"} <= {name for name, _ in wandb_history(records)}
    assert wandb_config(records) == json.loads((run / "config.json").read_text())


def test_finetune_and_evaluate_log_to_wandb(tmp_path, wandb_offline):
    from pipelines.rl.evaluate import EvaluateConfig, evaluate
    from pipelines.rl.finetune import FinetuneConfig, finetune

    run = finetune(FinetuneConfig(out=tmp_path / "ft", belief="none", benchmark="reach-v3",
                                  frames=20, num_envs=1, episodes_per_meta=1, max_steps=10,
                                  workers=1, experience=False, wandb=True,
                                  show_progress=False))
    records = wandb_records(wandb_offline)
    assert_same_curves(run, records)
    assert ("return", 20) in wandb_history(records)  # against frames, as TensorBoard
    assert wandb_config(records) == json.loads((run / "config.json").read_text())

    for old in wandb_offline.glob("wandb/offline-run-*"):
        old.rename(tmp_path / old.name)  # the next run alone in the directory
    report = evaluate(EvaluateConfig(out=tmp_path / "report", agent="random",
                                     benchmark="reach-v3", split="train", variations=1,
                                     episodes_per_meta=1, max_steps=5, num_envs=1, workers=1,
                                     wandb=True, show_progress=False))
    records = wandb_records(wandb_offline)
    logged = wandb_history(records)
    assert logged["eval_train_success", 0] == report["train"]["success"]
    assert logged["eval_train_task_return/reach-v3", 0] == pytest.approx(
        report["tasks"]["reach-v3"]["return"])
    assert wandb_config(records) == json.loads((tmp_path / "report" / "config.json").read_text())


def test_wandb_without_the_extra_says_how_to_install_it(small_collection, tmp_path,
                                                        monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # what an install without it gives: no module
    for args in (["pretrain", small_collection, "--out", tmp_path / "pre"],
                 ["finetune", "--out", tmp_path / "ft", "--belief", "none"],
                 ["evaluate", "--agent", "random", "--out", tmp_path / "report"]):
        result = invoke_craft(*args, "--wandb")
        assert result.exit_code == 2, result.output
        (line,) = result.output.strip().splitlines()
        assert 'pip install -e ".[tracking]"' in line
    assert list(tmp_path.iterdir()) == []
