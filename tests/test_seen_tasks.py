"""Held-out tasks, enforced: what a belief records of its training data, and the refusals of
craft evaluate and craft finetune --eval-every to score test tasks it has seen."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from conftest import invoke_craft, tiny_sizes

from craft_data.benchmarks import TaskVariations
from craft_model import build_belief, load_belief, save_belief
from pipelines.pretrain import PretrainConfig, pretrain
from pipelines.rl.finetune import FinetuneConfig, finetune
from pipelines.seen_tasks import (
    check_held_out,
    collection_settings,
    dataset_task_splits,
    pretraining_record,
    seen_test_tasks,
    with_online_training,
)


def tasks(*pairs: tuple[str, str]) -> list[TaskVariations]:
    return [TaskVariations(name, split, ()) for name, split in pairs]


def test_record_of_a_collection_and_of_a_dataset_that_does_not_say(small_collection, tmp_path):
    record = pretraining_record([str(small_collection)],
                                {str(small_collection): {"reach-v3", "push-v3"}})
    assert record["tasks"] == {"push-v3": ["train"], "reach-v3": ["train"]}
    assert record["datasets"] == [{"dataset": str(small_collection),
                                   "benchmark": "reach-v3,push-v3", "split": "train",
                                   "variations": 1}]
    foreign = tmp_path / "foreign"  # the same frames without craft collect's settings
    shutil.copytree(small_collection, foreign)
    (foreign / "meta" / "craft_collection.json").unlink()
    assert dataset_task_splits(collection_settings(foreign), ["reach-v3"]) == {
        "reach-v3": ["unknown"]}
    ml1_all = {"benchmark": "reach-v3", "split": "all", "tasks": {"reach-v3": "test"}}
    assert dataset_task_splits(ml1_all, ["reach-v3"]) == {"reach-v3": ["train", "test"]}


def test_which_scored_test_tasks_count_as_seen():
    ml1 = tasks(("reach-v3", "train"), ("reach-v3", "test"))
    assert seen_test_tasks({"tasks": {"reach-v3": ["train"]}}, ml1) == []
    assert seen_test_tasks({"tasks": {"reach-v3": ["train", "test"]}}, ml1) == ["reach-v3"]
    assert seen_test_tasks({"tasks": {"reach-v3": ["unknown"]}}, ml1) == ["reach-v3"]
    assert seen_test_tasks(None, ml1) is None
    ml10 = tasks(("reach-v3", "train"), ("door-close-v3", "test"), ("lever-pull-v3", "test"))
    record = {"tasks": {"reach-v3": ["train"], "door-close-v3": ["test"]}}
    assert seen_test_tasks(record, ml10) == ["door-close-v3"]
    with pytest.raises(ValueError, match="door-close-v3 that the belief was trained on"):
        check_held_out(record, ml10, False, "craft evaluate")
    assert check_held_out(record, ml10, True, "craft evaluate")["seen_test_tasks"] == [
        "door-close-v3"]
    assert check_held_out(None, ml10, False, "x") == {"pretraining_tasks": "unknown",
                                                       "seen_test_tasks": []}
    online = with_online_training({"tasks": {"reach-v3": ["unknown"]}},
                                  tasks(("push-v3", "train")))
    assert online["tasks"] == {"push-v3": ["train"], "reach-v3": ["unknown"]}
    assert with_online_training(None, ml1) is None


def test_pretraining_records_its_tasks_in_the_run_and_the_checkpoint(small_collection,
                                                                      tmp_path):
    run = pretrain(PretrainConfig(datasets=[small_collection], out=tmp_path / "run", steps=2,
                                  batch_size=2, checkpoint_every=2, show_progress=False,
                                  device="cpu", model=tiny_sizes("craft")))
    expected = {"push-v3": ["train"], "reach-v3": ["train"]}
    assert json.loads((run / "config.json").read_text())["trained_on"]["tasks"] == expected
    belief = load_belief(run)
    assert belief.trained_on["tasks"] == expected
    copy = load_belief(save_belief(belief, tmp_path / "copy"))  # carried by every save
    assert copy.trained_on == belief.trained_on
    meta = json.loads((tmp_path / "copy" / "config.json").read_text())
    meta["trained_on"] = {"tasks": ["reach-v3"]}
    (tmp_path / "copy" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="'trained_on' must be"):
        load_belief(tmp_path / "copy")


def seen_by(checkpoint, splits: list[str]) -> None:
    """Mark a run's belief checkpoint as trained on reach-v3's ``splits``."""
    path = checkpoint / "config.json"
    meta = json.loads(path.read_text())
    meta["trained_on"] = {"tasks": {"reach-v3": splits}, "datasets": []}
    path.write_text(json.dumps(meta))


@pytest.fixture(scope="module")
def frozen_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    torch.manual_seed(0)
    init = save_belief(build_belief("craft", state_dim=39, action_dim=4, **tiny_sizes("craft")),
                       root / "belief")
    return finetune(FinetuneConfig(
        out=root / "run", belief="craft", belief_mode="frozen", belief_init=str(init),
        frames=24, benchmark="reach-v3", num_envs=1, episodes_per_meta=2, max_steps=12,
        workers=1, checkpoint_every=1, experience=False, show_progress=False))


def test_evaluate_refuses_test_tasks_the_belief_saw_unless_allowed(frozen_run, tmp_path):
    common = ("--variations", "1", "--workers", "1", "--num-envs", "1", "--device", "cpu",
              "--quiet")
    args = ("--split", "test", *common)
    # no record (a foreign checkpoint): scored, and the report says the tasks are unknown
    result = invoke_craft("evaluate", frozen_run, "--out", tmp_path / "unknown", *args)
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "unknown" / "report.json").read_text())
    assert report["held_out"] == {"pretraining_tasks": "unknown", "seen_test_tasks": []}
    assert "pretraining tasks unknown" in (tmp_path / "unknown" / "report.md").read_text()

    seen = tmp_path / "seen"
    shutil.copytree(frozen_run, seen, symlinks=True)
    seen_by(seen / "checkpoints" / "last", ["train", "test"])
    result = invoke_craft("evaluate", seen, "--out", tmp_path / "refused", *args)
    assert result.exit_code == 2 and result.stderr.count("\n") == 1
    assert "test task(s) reach-v3 that the belief was trained on" in result.stderr
    assert "--allow-seen-tasks" in result.stderr and not (tmp_path / "refused").exists()
    # the training split of the same task is no test task: scored
    result = invoke_craft("evaluate", seen, "--out", tmp_path / "train", "--split", "train",
                          *common)
    assert result.exit_code == 0, result.output
    result = invoke_craft("evaluate", seen, "--out", tmp_path / "allowed", *args,
                          "--allow-seen-tasks")
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "allowed" / "report.json").read_text())
    assert report["held_out"]["seen_test_tasks"] == ["reach-v3"]
    assert "**Not held out:**" in (tmp_path / "allowed" / "report.md").read_text()


def test_finetune_eval_every_refuses_before_any_environment(tmp_path):
    torch.manual_seed(0)
    belief = build_belief("craft", state_dim=39, action_dim=4, **tiny_sizes("craft"))
    belief.trained_on = {"tasks": {"reach-v3": ["test"]}, "datasets": []}
    init = save_belief(belief, tmp_path / "belief")
    config = dict(out=tmp_path / "run", belief="craft", belief_mode="frozen",
                  belief_init=str(init), frames=24, benchmark="reach-v3", num_envs=1,
                  episodes_per_meta=2, max_steps=12, workers=1, experience=False,
                  show_progress=False, eval_every=1, eval_variations=1)
    with pytest.raises(ValueError, match="reach-v3 that the belief was trained on"):
        finetune(FinetuneConfig(**config))
    assert not (tmp_path / "run").exists()
    run = finetune(FinetuneConfig(**{**config, "allow_seen_tasks": True}))
    assert json.loads((run / "config.json").read_text())["held_out"]["seen_test_tasks"] == [
        "reach-v3"]
    # a belief learnt from scratch records its online training tasks
    scratch = finetune(FinetuneConfig(**{**config, "out": tmp_path / "scratch",
                                         "belief_mode": "scratch", "belief_init": None,
                                         "model": tiny_sizes("craft"), "experience": True}))
    assert load_belief(scratch).trained_on["tasks"] == {"reach-v3": ["train"]}
