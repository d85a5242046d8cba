"""A hub repo id resolves to the copy lerobot keeps in its snapshot cache, offline."""

from __future__ import annotations

import json
import os
import shutil

import pytest
import torch
from conftest import invoke_craft, run_craft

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


def place_model_in_hub_cache(checkpoint, cache, repo_id, commit="b" * 40):
    """The layout huggingface_hub's snapshot_download leaves for a model repo."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / commit
    shutil.copytree(checkpoint, snapshot)
    (repo / "refs").mkdir(exist_ok=True)
    (repo / "refs" / "main").write_text(commit)
    return snapshot


@pytest.fixture
def offline_hub(tmp_path, monkeypatch):
    """An empty huggingface_hub cache, offline: HF_HUB_OFFLINE for fresh processes, and the
    library's own switch (read once, at import) for this one."""
    import huggingface_hub.constants

    cache = tmp_path / "hub"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    return cache


def tiny_craft(tmp_path, name="belief"):
    from conftest import tiny_sizes

    from craft_model import build_belief, save_belief

    torch.manual_seed(0)
    return save_belief(build_belief("craft", state_dim=39, action_dim=4, **tiny_sizes("craft")),
                       tmp_path / name)


def test_belief_model_id_loads_offline_from_the_hub_cache(tmp_path, offline_hub):
    from conftest import tiny_sizes

    from craft_model.checkpoint import resolve_model
    from pipelines.rl.finetune import FinetuneConfig, prepare_belief

    saved = tiny_craft(tmp_path)
    snapshot = place_model_in_hub_cache(saved, offline_hub, "someone/craft-reach")
    assert resolve_model("someone/craft-reach") == snapshot
    config = FinetuneConfig(out=tmp_path / "run", belief="craft",
                            belief_init="someone/craft-reach", belief_mode="frozen",
                            benchmark="reach-v3", num_envs=1, episodes_per_meta=1,
                            max_steps=10, frames=10)
    belief = prepare_belief(config, torch.device("cpu"))
    assert belief.config.d_model == tiny_sizes("craft")["d_model"]
    with pytest.raises(ValueError, match="cannot open belief model nobody/nothing"):
        resolve_model("nobody/nothing")


def test_load_belief_and_craft_probe_take_a_hub_model_id(small_collection, tmp_path,
                                                         offline_hub):
    from craft_model import load_belief
    from craft_model.checkpoint import resolve_model

    saved = tiny_craft(tmp_path)
    snapshot = place_model_in_hub_cache(saved, offline_hub, "someone/craft-reach")
    assert resolve_model("someone/craft-reach") == snapshot
    loaded, original = load_belief("someone/craft-reach"), load_belief(saved)
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in original.state_dict().items())
    with pytest.raises(ValueError, match="cannot open belief model nobody/nothing"):
        load_belief("nobody/nothing")
    with pytest.raises(ValueError, match="no belief checkpoint at .*no such path"):
        load_belief(tmp_path / "no" / "such" / "run")

    # the CLI in a fresh process, offline: nothing imported before the environment is set
    out = run_craft("probe", "someone/craft-reach", small_collection, "--json", "--positions",
                    "1,10", env=dict(os.environ))
    result = json.loads(out.stdout)
    assert result["run"] == "someone/craft-reach" and result["model_type"] == "craft"
    assert result["positions"] == [1, 10] and result["tasks"] == ["push-v3", "reach-v3"]


def tampered(tmp_path, offline_hub, edit_config=None, edit_tensors=None) -> str:
    """A tiny belief in the hub cache as ``someone/tampered``, its config or tensors edited."""
    from safetensors.torch import load_file, save_file

    saved = tiny_craft(tmp_path, "original")
    repo = offline_hub / "models--someone--tampered"
    shutil.rmtree(repo, ignore_errors=True)
    snapshot = place_model_in_hub_cache(saved, offline_hub, "someone/tampered")
    if edit_config is not None:
        meta = json.loads((snapshot / "config.json").read_text())
        edit_config(meta)
        (snapshot / "config.json").write_text(json.dumps(meta))
    if edit_tensors is not None:
        tensors = load_file(str(snapshot / "model.safetensors"))
        edit_tensors(tensors)
        save_file(tensors, str(snapshot / "model.safetensors"))
    return "someone/tampered"


def test_a_tampered_hub_model_is_refused_naming_what_is_wrong(tmp_path, offline_hub):
    from craft_model import load_belief

    name = "state_embed.0.weight"
    original = tiny_craft(tmp_path, "reference")
    from safetensors.torch import load_file

    assert name in load_file(str(original / "model.safetensors"))
    cases = [
        (dict(edit_config=lambda m: m.update(loader="os.system")),
         r"unexpected keys \['loader'\]"),
        (dict(edit_config=lambda m: m["config"].update(trust_remote_code=True)),
         r"unexpected craft config fields \['trust_remote_code'\]"),
        (dict(edit_config=lambda m: m["config"].update(d_model=32)),
         r"does not match its craft config: .*: checkpoint \(16,?.*\) vs model \(32"),
        (dict(edit_tensors=lambda t: t.update({name: torch.zeros(3, 3)})),
         rf"does not match its craft config: {name}: checkpoint \(3, 3\) vs model"),
        (dict(edit_tensors=lambda t: t.update(payload=torch.zeros(1))),
         r"does not match its craft config: unexpected payload"),
        (dict(edit_tensors=lambda t: t.pop(name)),
         rf"does not match its craft config: missing {name}"),
    ]
    for edits, message in cases:
        repo_id = tampered(tmp_path, offline_hub, **edits)
        with pytest.raises(ValueError, match=message):
            load_belief(repo_id)


class Payload:
    """Unpickling this creates ``marker``: proof that something was unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


OPENED: list[str] | None = None


def record_open(event, args):
    if event == "open" and OPENED is not None and isinstance(args[0], str | os.PathLike):
        OPENED.append(os.fspath(args[0]))


def test_a_pickle_planted_in_the_snapshot_is_never_read(tmp_path, offline_hub):
    import pickle
    import sys

    from craft_model import load_belief

    global OPENED
    snapshot = place_model_in_hub_cache(tiny_craft(tmp_path), offline_hub, "someone/planted")
    marker = tmp_path / "unpickled"
    control = pickle.dumps(Payload(tmp_path / "control"))
    pickle.loads(control)
    assert (tmp_path / "control").exists()  # the payload works when something unpickles it
    for name in ("trainer_state.pt", "pytorch_model.bin", "optimizer.pkl"):
        (snapshot / name).write_bytes(pickle.dumps(Payload(marker)))
    (snapshot / "checkpoints" / "last").mkdir(parents=True)  # where a run keeps its checkpoint
    (snapshot / "checkpoints" / "last" / "config.json").write_text("not json")
    (snapshot / "README.md").write_text("---\nmodel_type: gru\nconfig: {d_model: 9}\n---\n"
                                         "!!python/object:os.system\n")  # a card is never read
    (snapshot / "eval.json").write_text("{broken")

    sys.addaudithook(record_open)
    OPENED = []
    try:
        belief = load_belief("someone/planted")
    finally:
        opened, OPENED = OPENED, None
    assert belief.model_type == "craft"
    assert not marker.exists()
    in_snapshot = {os.path.relpath(p, snapshot) for p in opened
                   if os.path.abspath(p).startswith(str(snapshot))}
    assert "config.json" in in_snapshot  # the hook saw the loader's reads
    assert in_snapshot <= {"config.json", "model.safetensors"}, in_snapshot


def test_repo_id_opens_from_lerobots_dataset_home_first(small_collection, tmp_path,
                                                        monkeypatch):
    """lerobot's order: ``$HF_LEROBOT_HOME/{repo_id}`` (lerobot-record's output, a copy placed
    by hand), then the hub cache; for info, pretrain, probe, export-mcap and push alike."""
    from pipelines.push import PushConfig

    home = tmp_path / "lerobot-home"
    recorded = home / "someone" / "recorded"
    shutil.copytree(small_collection, recorded)
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert resolve_dataset("someone/recorded") == recorded
    assert dataset_info("someone/recorded")["episodes"] == 4
    assert PushConfig(path="someone/recorded", repo_id="someone/recorded").path == recorded

    # in both places: the dataset home wins, as in lerobot
    place_in_hub_cache(small_collection, home, "someone/recorded")
    assert resolve_dataset("someone/recorded") == recorded
    shutil.rmtree(recorded)
    assert resolve_dataset("someone/recorded").is_relative_to(home / "hub")


def test_a_repo_id_found_nowhere_names_every_place_looked_at(tmp_path, monkeypatch):
    home = tmp_path / "lerobot-home"
    (home / "nobody" / "nothing").mkdir(parents=True)  # there, but no dataset
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    result = invoke_craft("info", "nobody/nothing")
    assert result.exit_code == 2
    (line,) = result.output.strip().splitlines()
    assert "nobody/nothing (no such directory)" in line
    assert f"{home / 'nobody' / 'nothing'} (no meta/info.json there)" in line
    assert f"the hub cache {home / 'hub'}" in line
