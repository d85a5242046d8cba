"""``--config FILE``: one TOML table per command, the flags given on the command line over it."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.main import app
from pipelines.collect import CollectConfig
from pipelines.config_file import load_section, merge_options
from pipelines.pretrain import PretrainConfig
from pipelines.rl.evaluate import EvaluateConfig
from pipelines.rl.finetune import config_from
from pipelines.rl.ppo import PPOConfig

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper_ml10.toml"
runner = CliRunner()


def test_the_shipped_recipe_builds_every_command(tmp_path):
    collect = merge_options("collect", CollectConfig, {"out": tmp_path / "data"}, PAPER)
    assert (collect.benchmark, collect.split, collect.variations) == ("ML10", "train", 50)
    assert collect.episodes_per_meta == 10 and collect.noise == (0.0, 0.3)
    assert not collect.record_actions
    pretrain = merge_options("pretrain", PretrainConfig,
                             {"datasets": [str(tmp_path / "data")], "out": tmp_path / "pre"},
                             PAPER, nested=("model",))
    assert (pretrain.belief, pretrain.batch_size, pretrain.lr) == ("craft", 10, 1e-3)
    assert pretrain.context_len is None  # whole meta-episodes
    finetune = config_from({"out": tmp_path / "ft"}, PAPER)
    assert finetune.ppo == PPOConfig() and finetune.belief_mode == "scratch"
    assert finetune.frames == 100_000_000
    evaluate = merge_options("evaluate", EvaluateConfig,
                             {"out": tmp_path / "report", "agent": "random"}, PAPER)
    assert (evaluate.split, evaluate.variations, evaluate.episodes_per_meta) == ("all", 50, 10)


def test_a_file_without_command_tables_is_one_commands_options(tmp_path):
    path = tmp_path / "plain.toml"
    path.write_text("variations = 3\nseed = 4\n")
    assert load_section(path, "collect", CollectConfig) == {"variations": 3, "seed": 4}
    path.write_text("[finetune]\nframes = 3\n")  # a table file: no [collect] means no options
    assert load_section(path, "collect", CollectConfig) == {}


def test_unknown_keys_and_bad_files_are_refused(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[collect]\nvariatons = 3\n")
    with pytest.raises(ValueError, match=r"\[collect\]: unknown options \['variatons'\]"):
        load_section(path, "collect", CollectConfig)
    path.write_text("[collect\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_section(path, "collect", CollectConfig)
    with pytest.raises(ValueError, match="no such file"):
        load_section(tmp_path / "none.toml", "collect", CollectConfig)


def one_line_error(args: list[str]) -> str:
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = [x for x in result.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_collect_flags_given_override_the_file_and_defaults_do_not(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[collect]\nvariations = 99\nmax_steps = 20\n")
    out = str(tmp_path / "data")
    # the file's value is read (the default 50 does not replace it) ...
    assert "--variations must be in 1..50, got 99" in one_line_error(
        ["collect", out, "--config", str(path)])
    # ... and a flag given replaces it (so the next check to fail is the flag's)
    assert "--max-steps must be at least 1, got 0" in one_line_error(
        ["collect", out, "--config", str(path), "--variations", "2", "--max-steps", "0"])
    assert "--commit-every must be at least 1" in one_line_error(
        ["collect", out, "--config", str(path), "--variations", "2", "--commit-every", "0"])
    assert not (tmp_path / "data").exists()


def test_pretrain_and_evaluate_read_their_tables(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('[pretrain]\nsteps = 0\nout = "r"\n[evaluate]\nvariations = 99\n')
    assert "--steps must be at least 1, got 0" in one_line_error(
        ["pretrain", str(tmp_path), "--config", str(path)])
    assert "--batch-size must be at least 1, got 0" in one_line_error(
        ["pretrain", str(tmp_path), "--config", str(path), "--steps", "5",
         "--batch-size", "0"])
    assert "--variations must be in 1..50, got 99" in one_line_error(
        ["evaluate", "--agent", "random", "--out", str(tmp_path / "rep"), "--config",
         str(path)])
    assert "pretrain needs --out" in one_line_error(["pretrain", str(tmp_path)])
