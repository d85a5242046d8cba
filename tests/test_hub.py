"""A hub repo id resolves to the copy lerobot keeps in its snapshot cache, offline."""

from __future__ import annotations

import json
import os
import shutil

import pytest
from conftest import run_craft

from craft_data.hub import resolve_dataset
from pipelines.info import dataset_info


def place_in_hub_cache(dataset, home, repo_id, revision="v3.0", commit="a" * 40):
    """The layout huggingface_hub's snapshot_download leaves under lerobot's cache_dir."""
    repo_dir = home / "hub" / f"datasets--{repo_id.replace('/', '--')}"
    snapshot = repo_dir / "snapshots" / commit
    shutil.copytree(dataset, snapshot, ignore=shutil.ignore_patterns(".craft*"))
    (repo_dir / "refs").mkdir(parents=True)
    (repo_dir / "refs" / revision).write_text(commit)
    return snapshot


def test_repo_id_opens_offline_from_the_hub_cache(small_collection, tmp_path, monkeypatch):
    home = tmp_path / "lerobot-home"
    snapshot = place_in_hub_cache(small_collection, home, "someone/metaworld-small")
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert resolve_dataset("someone/metaworld-small") == snapshot
    assert dataset_info("someone/metaworld-small")["episodes"] == 4

    # the CLI in a fresh process: nothing imported before the environment is set
    out = run_craft("info", "someone/metaworld-small", "--json", env=dict(os.environ))
    assert json.loads(out.stdout)["frames"] == 160


def test_unknown_repo_offline_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(ValueError, match="cannot open dataset nobody/nothing"):
        resolve_dataset("nobody/nothing")
    with pytest.raises(ValueError, match="neither a directory nor a hub repo id"):
        resolve_dataset("no such dir")


def test_belief_model_id_loads_offline_from_the_hub_cache(tmp_path, monkeypatch):
    from conftest import tiny_sizes

    from craft_data.hub import resolve_model
    from craft_model import build_belief, save_belief
    from pipelines.finetune import FinetuneConfig, prepare_belief

    saved = save_belief(build_belief("craft", state_dim=39, action_dim=4,
                                     **tiny_sizes("craft")), tmp_path / "belief")
    repo = tmp_path / "hub" / "models--someone--craft-reach"
    snapshot = repo / "snapshots" / ("b" * 40)
    shutil.copytree(saved, snapshot)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("b" * 40)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert resolve_model("someone/craft-reach") == snapshot
    config = FinetuneConfig(out=tmp_path / "run", belief="craft",
                            belief_init="someone/craft-reach", belief_mode="frozen",
                            benchmark="reach-v3", num_envs=1, episodes_per_meta=1,
                            max_steps=10, frames=10)
    import torch

    belief = prepare_belief(config, torch.device("cpu"))
    assert belief.config.d_model == tiny_sizes("craft")["d_model"]
    with pytest.raises(ValueError, match="cannot open belief model nobody/nothing"):
        resolve_model("nobody/nothing")
