"""``craft push``: the folder a model push sends, its model card, and clean offline failures.

No machine here reaches the hub: everything up to the upload call is checked on real runs,
and the upload itself (lerobot's push_to_hub for a dataset, upload_folder for a model) is
run for real with ``HF_HUB_OFFLINE=1``, where it must fail in one clear line.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest
import torch
from conftest import invoke_craft, run_craft, tiny_sizes

from craft_model import load_belief
from pipelines.push import PushConfig, build_model_folder

REPO_ID = "someone/craft-reach"
TOKEN = "hf_NotARealTokenButItMustNeverBePrinted0000"


@pytest.fixture(scope="module")
def pretrain_run(reach4, tmp_path_factory):
    from pipelines.pretrain import PretrainConfig, pretrain

    out = tmp_path_factory.mktemp("push") / "pre"
    return pretrain(PretrainConfig(
        datasets=[str(reach4)], out=out, steps=4, batch_size=2, context_len=40, log_every=2,
        checkpoint_every=2, val_fraction=0.5, model=tiny_sizes("craft"), show_progress=False,
        device="cpu"))


def is_pickle(data: bytes) -> bool:
    """A pickle (protocol 2+ starts with PROTO 0x80) or a torch.save zip archive."""
    return data[:1] == b"\x80" or data[:2] == b"PK"


def test_folder_and_card_of_a_pretraining_run(pretrain_run, reach4, monkeypatch):
    monkeypatch.setenv("HF_TOKEN", TOKEN)  # a login in place: it must not reach any file
    folder = build_model_folder(pretrain_run, REPO_ID)
    try:
        last = pretrain_run / "checkpoints" / "last"
        assert (last / "trainer_state.pt").is_file()  # the run has one; it must stay home
        assert sorted(p.name for p in folder.iterdir()) == [
            "README.md", "config.json", "eval.json", "model.safetensors"]
        assert not any(is_pickle(p.read_bytes()) for p in folder.iterdir())
        assert not any(TOKEN.encode() in p.read_bytes() for p in folder.iterdir())
        assert is_pickle((last / "trainer_state.pt").read_bytes())  # the check sees pickles
        for name in ("config.json", "model.safetensors"):
            assert (folder / name).read_bytes() == (last / name).read_bytes()
        evaluation = json.loads((folder / "eval.json").read_text())
        assert evaluation == json.loads((pretrain_run / "eval.json").read_text())
        assert evaluation["step"] == 4  # the checkpoint it describes
        # the folder is what a download gives: it loads to the run's own weights
        ours, theirs = load_belief(folder).state_dict(), load_belief(pretrain_run).state_dict()
        assert all(torch.equal(ours[k], theirs[k]) for k in theirs)

        card = (folder / "README.md").read_text()
        config = json.loads((pretrain_run / "config.json").read_text())
        assert card.startswith("---\nlibrary_name: craft\n")
        assert f"# {REPO_ID}" in card and "of type `craft`" in card
        assert "reads states and rewards only" in card
        assert "| `d_model` | 16 |" in card and "| `latent_dim` | 16 |" in card
        assert "`craft pretrain`, checkpoint `step-0000004`" in card
        assert f"| frames | {config['data']['frames']:,} |" in card
        assert "`reach4` (local)" in card and "reach-v3" in card
        # the tasks it was trained on travel in config.json, and the card says them
        meta = json.loads((folder / "config.json").read_text())
        assert meta["trained_on"]["tasks"] == {"reach-v3": ["train"]}
        assert "| reach-v3 | train |" in card
        assert f"| loss | {evaluation['validation']['loss']:.4g} |" in card
        probe = evaluation["probe"]  # two held-out variations: the probes could be scored
        assert probe is not None
        table = {line.split()[0]: line.split()[1:] for line in card.splitlines()
                 if line.split() and line.split()[0] in ("metric", "accuracy", "reward_r2")}
        assert table["metric"] == [f"p={p}" for p in probe["positions"]]
        for metric in ("accuracy", "reward_r2"):
            assert table[metric] == ["-" if probe[metric][str(p)] is None else
                                     f"{probe[metric][str(p)]:.3f}" for p in probe["positions"]]
        assert f'load_belief("{REPO_ID}")' in card
        assert f"--belief-init {REPO_ID}" in card and f"craft probe {REPO_ID}" in card
        # no machine path goes public
        assert str(reach4.parent) not in card and str(pretrain_run) not in card
    finally:
        shutil.rmtree(folder)


def test_an_older_checkpoint_goes_up_without_the_runs_figures(pretrain_run):
    folder = build_model_folder(pretrain_run / "checkpoints" / "step-0000002", REPO_ID)
    try:
        assert sorted(p.name for p in folder.iterdir()) == [
            "README.md", "config.json", "model.safetensors"]
        card = (folder / "README.md").read_text()
        assert "checkpoint `step-0000002`" in card
        assert "describes step 4, not step-0000002" in card
    finally:
        shutil.rmtree(folder)


def test_a_finetune_run_sends_its_belief_only(pretrain_run, tmp_path):
    from pipelines.rl.finetune import FinetuneConfig, finetune

    run = finetune(FinetuneConfig(
        out=tmp_path / "ft", belief="craft", belief_init=str(pretrain_run), belief_mode="frozen",
        benchmark="reach-v3", num_envs=2, episodes_per_meta=2, max_steps=12, workers=1,
        frames=48, experience=False, show_progress=False, device="cpu"))
    last = run / "checkpoints" / "last"
    assert {"policy.safetensors", "trainer_state.pt"} <= {p.name for p in last.iterdir()}
    folder = build_model_folder(run, REPO_ID)
    try:
        assert sorted(p.name for p in folder.iterdir()) == [
            "README.md", "config.json", "model.safetensors"]
        card = (folder / "README.md").read_text()
        assert "`craft finetune` (online PPO meta-training)" in card
        assert "policy is not part of this repo" in card
        assert "`frozen`, initialised from `pre` (local)" in card
        assert "reach-v3, first 50 variations" in card and "| frames | 48 |" in card
        assert "No evaluation figures: the run has no eval.json." in card
        assert str(tmp_path) not in card
    finally:
        shutil.rmtree(folder)


def offline_env(tmp_path) -> dict:
    """A fresh process's environment: offline hub, a token it must never show, own TMPDIR."""
    tmp = tmp_path / "tmpdir"
    tmp.mkdir()
    return {**os.environ, "HF_HUB_OFFLINE": "1", "HF_TOKEN": TOKEN, "TMPDIR": str(tmp)}


def tree(path) -> dict:
    return {str(p.relative_to(path)): p.stat().st_mtime_ns for p in sorted(path.rglob("*"))}


def test_model_push_offline_fails_in_one_line_and_leaves_nothing(pretrain_run, tmp_path):
    env = offline_env(tmp_path)
    before = tree(pretrain_run)
    result = run_craft("push", pretrain_run, "--repo-id", REPO_ID, "--private", check=False,
                       env=env)
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith(f"error: cannot push to {REPO_ID}: the hub gave "
                                    "OfflineModeIsEnabled")
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    assert TOKEN not in result.stdout + result.stderr
    assert "no hub token found" not in result.stderr  # HF_TOKEN was seen, not shown
    assert tree(pretrain_run) == before  # nothing written into the run
    assert not list((tmp_path / "tmpdir").iterdir())  # the assembled folder was removed


def test_dataset_push_offline_goes_through_lerobot_and_fails_cleanly(reach4, tmp_path):
    before = tree(reach4)
    result = run_craft("push", reach4, "--repo-id", "someone/reach4", check=False,
                       env=offline_env(tmp_path))
    assert result.returncode == 2, result.stderr
    # lerobot's push_to_hub got as far as creating the dataset repo
    assert result.stderr.startswith("error: cannot push to someone/reach4: the hub gave "
                                    "OfflineModeIsEnabled: Cannot reach")
    assert "repos/create" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and TOKEN not in result.stderr
    assert tree(reach4) == before


def test_bad_push_arguments_are_one_line_errors(pretrain_run, tmp_path):
    with pytest.raises(ValueError, match="--repo-id must be a hub repo id"):
        PushConfig(path=pretrain_run, repo_id="no-owner")
    assert PushConfig(path=pretrain_run, repo_id=REPO_ID).kind == "model"
    cases = [
        (("push", pretrain_run, "--repo-id", "a/b/c"), "--repo-id must be a hub repo id"),
        (("push", tmp_path / "missing", "--repo-id", REPO_ID), "no such file or directory"),
        (("push", tmp_path, "--repo-id", REPO_ID),
         "is neither a LeRobot dataset (no meta/info.json) nor a belief checkpoint"),
    ]
    for args, message in cases:
        result = invoke_craft(*args)
        assert result.exit_code == 2, result.output
        assert message in result.stderr
    # a checkpoint whose weights do not match its config is refused before any upload
    broken = tmp_path / "broken"
    shutil.copytree(pretrain_run / "checkpoints" / "last", broken)
    meta = json.loads((broken / "config.json").read_text())
    meta["config"]["d_model"] = 32
    (broken / "config.json").write_text(json.dumps(meta))
    result = invoke_craft("push", broken, "--repo-id", REPO_ID)
    assert result.exit_code == 2 and "does not match its craft config" in result.stderr
