"""craft pretrain: a real (tiny) training run on collected and foreign datasets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import REPO, invoke_craft
from safetensors.torch import load_file
from test_contexts import foreign_dataset
from test_hub import place_in_hub_cache

from craft_model import load_belief
from pipelines.pretrain import (
    RESUME_BEFORE,
    RESUME_IDENTITY,
    PretrainConfig,
    model_overrides,
    prepare_data,
    pretrain,
    warmed_lr,
)
from pipelines.run_dir import check_same_settings

TINY = {"d_model": 32, "n_heads": 2, "ffn_dim": 64}


def tiny(datasets, out, **kw) -> PretrainConfig:
    defaults = dict(steps=6, batch_size=2, context_len=40, log_every=2, checkpoint_every=3,
                    val_fraction=0.5, model=TINY if kw.get("belief", "craft").startswith(
                        "craft") else {"hidden_size": 16}, show_progress=False, device="cpu")
    return PretrainConfig(datasets=[str(d) for d in datasets], out=out, **{**defaults, **kw})


def weights(run):
    return load_file(str(run / "checkpoints" / "last" / "model.safetensors"))


def test_run_writes_what_it_promises(small_collection, tmp_path):
    run = pretrain(tiny([small_collection], tmp_path / "run"))
    config = json.loads((run / "config.json").read_text())
    assert config["belief"] == "craft" and config["model_config"]["d_model"] == 32
    assert config["data"]["window_shares"] == [1.0]
    # the goal recipe's CRAFT: reward tokens with their state, embedded wide; the joint
    # memory; a 16-dimensional latent; rewards on the symlog scale
    assert {k: config["model_config"][k] for k in ("reward_state", "reward_embed_dim",
                                                   "cross_kv", "latent_dim",
                                                   "reward_scale")} == {
        "reward_state": True, "reward_embed_dim": 256, "cross_kv": "joint", "latent_dim": 16,
        "reward_scale": "symlog"}
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train = [x for x in lines if "loss" in x]
    assert [x["step"] for x in train] == [2, 4, 6]
    assert {"step", "loss", "reward_mse", "kl", "tokens_per_s"} <= set(train[0])
    assert any("val_loss" in x for x in lines)
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert (run / "checkpoints" / "last").resolve().name == "step-0000006"
    evaluation = json.loads((run / "eval.json").read_text())
    assert evaluation["validation"]["loss"] > 0
    # one held-out variation cannot be cross-validated: the probe says so, the rest stays
    assert evaluation["probe"] is None and "variations" in evaluation["probe_skipped"]
    belief = load_belief(run)  # a run dir: checkpoints/last, rebuilt without flags
    assert belief.model_type == "craft" and belief.config.d_model == 32
    # the statistics of the training data travel with the weights
    assert torch.allclose(belief.state_std[36:39], torch.ones(3))


@pytest.mark.parametrize("lr_warmup", [0, 4])
def test_resume_reaches_the_uninterrupted_weights(small_collection, tmp_path, lr_warmup):
    whole = pretrain(tiny([small_collection], tmp_path / "whole", lr_warmup=lr_warmup))
    first = pretrain(tiny([small_collection], tmp_path / "split", steps=3, lr_warmup=lr_warmup))
    resumed = pretrain(tiny([small_collection], first, resume=True, lr_warmup=lr_warmup))
    a, b = weights(whole), weights(resumed)
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(x)["step"] for x in (resumed / "metrics.jsonl").read_text().splitlines()
             if "loss" in json.loads(x)]
    assert steps == [2, 3, 4, 6]  # the first part ended (and logged) at step 3
    with pytest.raises(ValueError, match="exists; pass --resume"):
        pretrain(tiny([small_collection], whole))
    with pytest.raises(ValueError, match="other settings: lr"):
        pretrain(tiny([small_collection], whole, lr=5e-4, resume=True, steps=9,
                      lr_warmup=lr_warmup))


def test_warmup_raises_the_step_size_linearly_then_holds_it(small_collection, tmp_path):
    assert [warmed_lr(1e-3, 4, s) for s in (1, 2, 4, 5, 100)] == pytest.approx(
        [2.5e-4, 5e-4, 1e-3, 1e-3, 1e-3])
    assert warmed_lr(1e-3, 0, 1) == 1e-3
    warm = pretrain(tiny([small_collection], tmp_path / "warm", lr=1e-3, lr_warmup=4))
    logged = [json.loads(x) for x in (warm / "metrics.jsonl").read_text().splitlines()]
    assert [x["lr"] for x in logged if "loss" in x] == pytest.approx([5e-4, 1e-3, 1e-3])
    flat = weights(pretrain(tiny([small_collection], tmp_path / "flat", lr=1e-3)))
    assert any(not torch.equal(flat[k], v) for k, v in weights(warm).items())
    with pytest.raises(ValueError, match="--lr-warmup must be >= 0"):
        tiny([small_collection], tmp_path / "bad", lr_warmup=-1)


def test_kill_never_leaves_a_half_written_last(small_collection, tmp_path):
    run = tmp_path / "killed"
    args = [sys.executable, "-m", "cli.main", "pretrain", str(small_collection), "--out",
            str(run), "--steps", "100000", "--batch-size", "2", "--context-len", "40",
            "--checkpoint-every", "1", "--log-every", "1", "--device", "cpu", "--quiet",
            "--model", "d_model=32", "--model", "n_heads=2", "--model", "ffn_dim=64"]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not list((run / "checkpoints").glob("step-*")) if run.exists() else True:
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.5)  # checkpoints are being written every step now
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    last = run / "checkpoints" / "last"
    belief = load_belief(last)  # complete: config, weights and trainer state all there
    assert (last / "trainer_state.pt").is_file() and belief.model_type == "craft"
    done = int(last.resolve().name[5:])
    steps_at = args.index("--steps") + 1
    args[steps_at] = str(done + 2)
    result = invoke_craft(*args[3:], "--resume")
    assert result.exit_code == 0, result.output
    assert last.resolve().name == f"step-{done + 2:07d}"
    logged = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()
              if "loss" in json.loads(x)]
    assert logged == list(range(1, done + 3))  # nothing lost or doubled around the kill


@pytest.mark.parametrize("belief", ["gru", "varibad", "craft-sd"])
def test_every_model_pretrains(small_collection, tmp_path, belief):
    run = pretrain(tiny([small_collection], tmp_path / belief, belief=belief, steps=2,
                        checkpoint_every=2))
    assert load_belief(run, expected_type=belief).model_type == belief
    with pytest.raises(ValueError, match=f"holds a '{belief}' belief model, expected 'craft'"):
        load_belief(run, expected_type="craft")


def test_foreign_schema_with_images_pretrains_with_state_key(tmp_path):
    root = foreign_dataset(tmp_path / "foreign")
    run = pretrain(tiny([root], tmp_path / "run", state_key="observation.environment_state",
                        steps=2, checkpoint_every=2, context_len=None))
    assert load_belief(run).config.state_dim == 39
    result = invoke_craft("pretrain", root, "--out", tmp_path / "bad", "--state-key",
                          "observation.nothing", "--steps", "2")
    assert result.exit_code == 2 and "its columns are:" in result.stderr
    assert "observation.environment_state" in result.stderr


def test_hub_repo_id_offline(small_collection, tmp_path, monkeypatch):
    home = tmp_path / "home"
    place_in_hub_cache(small_collection, home, "someone/metaworld-small")
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    run = pretrain(tiny(["someone/metaworld-small"], tmp_path / "run", steps=2,
                        checkpoint_every=2))
    assert json.loads((run / "config.json").read_text())["data"]["frames"] == 160


def test_bad_input(small_collection, tmp_path):
    root = foreign_dataset(tmp_path / "nan", with_nan_in=2, images=False)
    result = invoke_craft("pretrain", root, "--out", tmp_path / "r1", "--state-key",
                          "observation.environment_state")
    assert result.exit_code == 2 and "episode 2" in result.stderr
    result = invoke_craft("pretrain", small_collection, "--out", tmp_path / "r2",
                          "--context-len", "20000")
    assert result.exit_code == 2 and "longer than the craft model allows" in result.stderr
    result = invoke_craft("pretrain", small_collection, "--out", tmp_path / "r3",
                          "--belief", "transformer")
    assert result.exit_code == 2 and "valid: craft" in result.stderr
    result = invoke_craft("pretrain", small_collection, "--out", tmp_path / "r4",
                          "--dataset-weights", "1,3")
    assert result.exit_code == 2 and "gives 2 weights for 1 datasets" in result.stderr
    assert not any((tmp_path / r).exists() for r in ("r1", "r2", "r3", "r4"))


def test_probe_command_and_eval_probe(tmp_path):
    from pipelines.collect import CollectConfig, collect

    data = tmp_path / "reach"
    collect(CollectConfig(out=data, benchmark="reach-v3", split="train", variations=6,
                          episodes_per_meta=2, max_steps=30, workers=1), show_progress=False)
    run = pretrain(tiny([data], tmp_path / "run", belief="gru", steps=4, checkpoint_every=4,
                        val_fraction=0.5, context_len=None))
    evaluation = json.loads((run / "eval.json").read_text())
    assert evaluation["val_variations"] == 3
    assert set(evaluation["probe"]["goal_r2"]) == {"1", "10"}  # positions inside 60 frames
    result = invoke_craft("probe", run, data, "--json", "--positions", "1,10,59,500")
    assert result.exit_code == 0, result.output
    table = json.loads(result.stdout)
    assert table["positions"] == [1, 10, 59] and table["tasks"] == ["reach-v3"]
    assert table["chance"] == 1.0 and table["reward_r2"]["59"] is not None
    text = invoke_craft("probe", run, data).stdout
    # default positions 1, 10, 100, ...: those beyond the 60-frame contexts are left out
    assert text.splitlines()[1].split() == ["metric", "p=1", "p=10"]
    assert "goal_r2_mean" in text


def test_the_step_size_defaults_to_the_recipes_for_the_model_type(tmp_path):
    def lr(**kw):
        return PretrainConfig(datasets=["d"], out=tmp_path, **kw).lr

    assert lr() == 1e-4  # craft under the goal recipe
    assert lr(belief="gru") == lr(belief="varibad") == lr(belief="craft-sd") == 1e-3
    assert lr(recipe="paper") == 1e-3  # the paper's ELBO with the paper's step size
    assert lr(lr=5e-4) == lr(belief="gru", lr=5e-4) == 5e-4  # given, it wins
    # a CRAFT run recorded at the paper's step size resumes only when asked for it
    recorded = PretrainConfig(datasets=["d"], out=tmp_path, lr=1e-3)
    (tmp_path / "config.json").write_text(json.dumps(recorded.to_json()))
    with pytest.raises(ValueError, match="lr 0.001 \\(asked 0.0001\\)"):
        check_same_settings(tmp_path, PretrainConfig(datasets=["d"], out=tmp_path).to_json(),
                            RESUME_IDENTITY, RESUME_BEFORE)


def test_dataset_weights_set_each_datasets_share_of_windows(small_collection, reach4,
                                                            tmp_path):
    # small_collection's meta-episodes are 80 frames, reach4's 60: a window's length says
    # which dataset it came from
    datasets = [small_collection, reach4]
    even = prepare_data(tiny(datasets, tmp_path / "a", val_fraction=0.2, context_len=None))
    sizes = np.bincount(even.data.context_sources[even.train], minlength=2)
    assert even.window_shares() == pytest.approx(list(sizes / sizes.sum()))
    weighted = prepare_data(tiny(datasets, tmp_path / "b", val_fraction=0.2, context_len=None,
                                 dataset_weights=[1, 3]))
    assert weighted.window_shares() == pytest.approx([0.25, 0.75])
    rng = np.random.default_rng(0)
    lengths = np.concatenate([weighted.train_windows(50, rng).valid.sum(1)
                              for _ in range(40)])
    assert set(lengths) == {60, 80} and abs(np.mean(lengths == 60) - 0.75) < 0.04
    for bad, message in (([1], "gives 1 weights for 2 datasets"),
                         ([1, 0], "must all be positive")):
        with pytest.raises(ValueError, match=message):
            tiny(datasets, tmp_path / "c", dataset_weights=bad)
    # a resumed run keeps its weights; one from before the option drew evenly
    recorded = tiny(datasets, tmp_path, dataset_weights=[1, 3]).to_json()
    (tmp_path / "config.json").write_text(json.dumps(recorded))
    with pytest.raises(ValueError, match="dataset_weights \\[1.0, 3.0\\] \\(asked None\\)"):
        check_same_settings(tmp_path, tiny(datasets, tmp_path).to_json(), RESUME_IDENTITY,
                            RESUME_BEFORE)
    (tmp_path / "config.json").write_text(json.dumps(
        {k: v for k, v in recorded.items() if k != "dataset_weights"}))
    check_same_settings(tmp_path, tiny(datasets, tmp_path).to_json(), RESUME_IDENTITY,
                        RESUME_BEFORE)


def test_the_goal_recipe_builds_its_architecture_per_model_type(tmp_path):
    def overrides(**kw):
        return model_overrides(PretrainConfig(datasets=["d"], out=tmp_path, **kw))

    craft = {"reward_state": True, "reward_embed_dim": 256, "cross_kv": "joint",
             "latent_dim": 16, "reward_scale": "symlog"}
    assert craft.items() <= overrides().items()
    # the GRU's and VariBAD's latents are as wide and their rewards on the same scale; their
    # reward embeddings (a field of the same name) their own
    for belief in ("gru", "varibad"):
        theirs = overrides(belief=belief)
        assert theirs["latent_dim"] == 16 and theirs["reward_scale"] == "symlog"
        assert not {"reward_state", "reward_embed_dim", "cross_kv"} & set(theirs)
    # the paper's ELBO keeps the paper's models; craft-sd, whose architecture was not
    # measured, its own
    for kw in ({"recipe": "paper"}, {"recipe": "paper", "belief": "gru"},
               {"recipe": "paper", "belief": "varibad"}, {"belief": "craft-sd"}):
        assert not set(craft) & set(overrides(**kw)), kw
    # --model wins over the recipe, field by field
    mine = overrides(model={"reward_state": False, "latent_dim": 5})
    assert mine["reward_state"] is False and mine["latent_dim"] == 5
    assert mine["cross_kv"] == "joint"


def test_a_run_from_before_the_recipe_resumes_as_the_paper_elbo_it_was(tmp_path):
    """Settings added since a run began (recipe, relabel) read as what they meant then."""
    config = PretrainConfig(datasets=["d"], out=tmp_path, recipe="paper", decode="next",
                            relabel=False, goal_weight=0.0)
    old = {k: v for k, v in config.to_json().items() if k not in ("recipe", "relabel")}
    (tmp_path / "config.json").write_text(json.dumps(old))
    check_same_settings(tmp_path, config.to_json(), RESUME_IDENTITY, RESUME_BEFORE)
    new_default = PretrainConfig(datasets=["d"], out=tmp_path)
    with pytest.raises(ValueError, match="recipe 'paper' \\(asked 'goal'\\)"):
        check_same_settings(tmp_path, new_default.to_json(), RESUME_IDENTITY, RESUME_BEFORE)
