"""build_belief / save_belief / load_belief, and configuration validation."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import tiny_sizes

from craft_model import (
    CraftConfig,
    GRUConfig,
    VariBADConfig,
    arrival_rewards,
    build_belief,
    load_belief,
    save_belief,
)

MODELS = ["craft", "craft-sd", "gru", "varibad"]
S, A = 4, 2


def tiny(name: str, **overrides):
    sizes = tiny_sizes(name)
    return build_belief(name, state_dim=S, action_dim=A, **{**sizes, **overrides})


def outputs(belief):
    g = torch.Generator().manual_seed(0)
    states = torch.randn(2, 9, S, generator=g)
    resets = torch.zeros(2, 9, dtype=torch.bool)
    resets[:, 5] = True
    rho = arrival_rewards(torch.randn(2, 9, generator=g), resets)
    actions = torch.randn(2, 9, A, generator=g)
    return belief.infer(states, rho, resets, actions)


@pytest.mark.parametrize("name", MODELS)
def test_save_load_round_trip(name, tmp_path, monkeypatch):
    belief = tiny(name, state_mean=torch.arange(S) * 1.0, state_std=torch.full((S,), 2.0),
                  reward_mean=0.5, reward_std=4.0).eval()
    save_belief(belief, tmp_path / "run" / "checkpoints" / "last")
    meta = json.loads((tmp_path / "run/checkpoints/last/config.json").read_text())
    assert meta["model_type"] == name and meta["version"] == 1

    def no_pickle(*args, **kwargs):
        raise AssertionError("load_belief must not unpickle")

    monkeypatch.setattr(torch, "load", no_pickle)
    for path in (tmp_path / "run", tmp_path / "run/checkpoints/last",
                 tmp_path / "run/checkpoints/last/model.safetensors"):
        loaded = load_belief(path, expected_type=name)
        assert loaded.model_type == name and loaded.config == belief.config
        assert torch.equal(loaded.state_std, belief.state_std)
        assert loaded.reward_mean.item() == 0.5
        for x, y in zip(outputs(loaded), outputs(belief), strict=True):
            assert torch.equal(x, y)


def test_load_of_another_model_type_errors(tmp_path):
    save_belief(tiny("craft-sd"), tmp_path)
    with pytest.raises(ValueError, match="'craft-sd'.*expected 'craft'"):
        load_belief(tmp_path, expected_type="craft")


def test_load_rejects_unexpected_config_and_mismatched_weights(tmp_path):
    save_belief(tiny("gru"), tmp_path)
    config_path = tmp_path / "config.json"
    meta = json.loads(config_path.read_text())

    meta["config"]["hiden_size"] = 3
    config_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unexpected gru config fields \\['hiden_size'\\]"):
        load_belief(tmp_path)

    del meta["config"]["hiden_size"]
    meta["config"]["hidden_size"] = 32  # weights were saved with 16
    config_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="does not match.*gru.weight_hh_l0"):
        load_belief(tmp_path)

    meta["config"]["hidden_size"] = 16
    meta["model_type"] = "transformer"
    config_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unknown belief model type 'transformer'"):
        load_belief(tmp_path)

    with pytest.raises(ValueError, match="no belief checkpoint"):
        load_belief(tmp_path / "elsewhere")


def test_build_by_config_object_and_names():
    belief = build_belief(CraftConfig(state_dim=39, action_dim=4))
    assert belief.model_type == "craft"
    cfg = belief.config
    assert (cfg.d_model, cfg.n_blocks, cfg.n_heads, cfg.ffn_dim, cfg.state_embed_dim,
            cfg.reward_embed_dim, cfg.latent_dim, cfg.reward_decoder_layers) == (
        256, 1, 4, 512, 32, 16, 5, (64, 64, 32))
    assert (cfg.beta_reward, cfg.beta_state, cfg.beta_kl) == (10.0, 200.0, 0.1)
    assert build_belief("craft-sd", 39, 4).state_decoder is not None
    assert build_belief(CraftConfig(state_dim=3), d_model=32).config.d_model == 32
    assert build_belief("varibad", 39, 4).config.decode_state


@pytest.mark.parametrize("make,match", [
    (lambda: build_belief("mamba", 3, 1), "unknown belief model type 'mamba'"),
    (lambda: build_belief("craft-sd", 3, 2, decode_state=False), "requires decode_state=True"),
    (lambda: build_belief("craft", 3, 1, n_hidden=2), "unexpected craft config fields"),
    (lambda: CraftConfig(state_dim=3, d_model=30, n_heads=4), "divisible by n_heads"),
    (lambda: CraftConfig(state_dim=3, d_model=12, n_heads=4), "must be even"),
    (lambda: CraftConfig(state_dim=3, decode="future"), "decode must be one of"),
    (lambda: CraftConfig(state_dim=0), "state_dim must be a positive"),
    (lambda: CraftConfig(state_dim=3, decode_state=True), "needs actions"),
    (lambda: VariBADConfig(state_dim=3), "varibad conditions on actions"),
    (lambda: GRUConfig(state_dim=3, reward_decoder_layers=(64, 0)), "positive layer widths"),
    (lambda: GRUConfig(state_dim=3, dropout=1.0), "dropout must be in"),
])
def test_config_errors_are_precise(make, match):
    with pytest.raises(ValueError, match=match):
        make()
