"""``craft plot`` and ``craft compare`` on small hand-made runs, a tiny belief and a tiny
finetune run, with real matplotlib and UMAP."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import invoke_craft, tiny_sizes
from PIL import Image

from craft_model import CraftConfig, build_belief, save_belief
from pipelines.compare import compare_runs
from pipelines.plots import dataset_latents, make_plots, plot_runs
from pipelines.run_dir import new_checkpoint_dir, publish_checkpoint
from pipelines.run_groups import BELIEF_FIELDS_BEFORE, group_label, group_runs, load_runs

CURVES = {"learning_return.png", "learning_success.png", "final_return_gain.png",
          "final_success_gain.png"}
LATENT = ("latent_pairwise", "latent_umap", "latent_heatmap")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FINETUNE = dict(belief="craft", belief_mode="scratch", benchmark="ML10", frames=20_000,
                num_envs=2, episodes_per_meta=2, max_steps=50)


def write_run(path: Path, config: dict, records: list[dict]) -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(config))
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def update(step: int, ret: float, success: float, final_ret: float, final_success: float,
           evaluated: bool, tasks: dict[str, float]) -> dict:
    """One metrics.jsonl line as craft finetune writes it (200 frames per update)."""
    record = {"step": step, "frames": 200 * step, "return": ret, "success": success,
              "final_return": final_ret, "final_success": final_success,
              "task_success": tasks, "sps": 1000.0}
    if evaluated:
        for split, scale in (("train", 1.0), ("test", 0.5)):  # test tasks: half as good
            record.update({f"eval_{split}_return": ret * scale,
                           f"eval_{split}_success": success * scale,
                           f"eval_{split}_final_return": final_ret * scale,
                           f"eval_{split}_final_success": final_success * scale,
                           f"eval_{split}_task_success": {t: v * scale for t, v in tasks.items()}})
    return record


@pytest.fixture
def runs(tmp_path) -> list[Path]:
    """Two seeds of one evaluated config (craft-s0, craft-s1) and another config (gru-s0)
    that logged its training rollouts only."""
    made = []
    for name, seed, belief, level, evaluated in (("craft-s0", 0, "craft", 0.5, True),
                                                  ("craft-s1", 1, "craft", 0.6, True),
                                                  ("gru-s0", 0, "gru", 0.2, False)):
        records = [update(step, 100 * level * step, level * step / 4, 120 * level * step,
                          min(1.0, level * step / 3), evaluated,
                          {"reach-v3": level, "push-v3": level / 2})
                   for step in range(1, 5)]
        made.append(write_run(tmp_path / name, {**FINETUNE, "belief": belief, "seed": seed,
                                                "out": str(tmp_path / name)}, records))
    return made


def assert_pngs(paths: list[Path], names: set[str]) -> None:
    assert {p.name for p in paths} == names
    for path in paths:
        data = path.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5_000, path
        with Image.open(path) as image:
            image.verify()
        with Image.open(path) as image:
            assert image.info["dpi"][0] >= 150 and min(image.size) >= 400


def test_learning_curves_of_several_runs(runs, tmp_path):
    paths = plot_runs(runs, tmp_path / "figures")
    assert_pngs(paths, CURVES)  # no belief checkpoint in these runs: no latent figures
    assert all(p.parent == tmp_path / "figures" for p in paths)


def test_seeds_of_one_config_form_one_group(runs, tmp_path):
    groups = group_runs(load_runs(runs))
    assert [(g.label, [r.name for r in g.runs]) for g in groups] == [
        ("craft", ["craft-s0", "craft-s1"]), ("gru-s0", ["gru-s0"])]
    assert group_label(["ml10_seed1", "ml10_seed2"]) == "ml10"
    assert group_label(["a", "b"]) == "a+"
    # same basename under two parents: names keep enough of the path to tell them apart
    other = write_run(tmp_path / "again" / "craft-s0", {**FINETUNE, "seed": 5},
                      [update(1, 1.0, 0.1, 1.0, 0.1, False, {})])
    names = [r.name for r in load_runs([runs[0], other])]
    assert len(set(names)) == 2 and names[1] == "again-craft-s0"


def test_a_run_recorded_before_a_belief_field_existed_groups_with_its_default(tmp_path):
    """A belief config field added since (cross_rope) is read as its default where an older
    run's config lacks it; a run that set it otherwise stays apart."""
    belief = {"d_model": 256, "cross_kv": "split"}
    line = [update(1, 1.0, 0.1, 1.0, 0.1, False, {})]
    made = [write_run(tmp_path / name, {**FINETUNE, "seed": seed, "belief_config": config},
                      line)
            for name, seed, config in (("c-s0", 0, belief),
                                       ("c-s1", 1, {**belief, "cross_rope": True}),
                                       ("c-s2", 2, {**belief, "cross_rope": False}))]
    groups = group_runs(load_runs(made))
    assert [[r.name for r in g.runs] for g in groups] == [["c-s0", "c-s1"], ["c-s2"]]
    # the table holds the fields' defaults, so that it cannot drift from the model's config
    defaults = {f.name: f.default for f in dataclasses.fields(CraftConfig)}
    assert BELIEF_FIELDS_BEFORE == {k: defaults[k] for k in BELIEF_FIELDS_BEFORE}


def test_compare_table_is_mean_and_std_over_seeds(runs, tmp_path):
    table = compare_runs(runs, tmp_path / "table.md", last=2)
    assert (tmp_path / "table.md").read_text() == table
    rows = {line.split(" | ")[0].strip("| "): [c.strip(" |") for c in line.split(" | ")[1:]]
            for line in table.splitlines() if line.startswith("| ")}
    assert rows["metric"] == ["craft (n=2)", "gru-s0 (n=1)"]

    def by_hand(level: float, steps=(3, 4)) -> dict:
        mean = lambda f: float(np.mean([f(s) for s in steps]))  # noqa: E731
        return {"success": mean(lambda s: level * s / 4),
                "return": mean(lambda s: 100 * level * s),
                "final_success": mean(lambda s: min(1.0, level * s / 3)),
                "final_return": mean(lambda s: 120 * level * s)}

    seeds = [by_hand(0.5), by_hand(0.6)]
    success = [s["success"] for s in seeds]  # 0.4375, 0.525
    assert rows["success (train)"][0] == f"{np.mean(success):.3f} ± {np.std(success, ddof=1):.3f}"
    gain = [s["final_return"] - s["return"] for s in seeds]
    assert rows["R_f - mean R (train)"][0] == f"{np.mean(gain):.1f} ± {np.std(gain, ddof=1):.1f}"
    test_success = [s["final_success"] * 0.5 for s in seeds]
    assert rows["final success S_f (test)"][0] == \
        f"{np.mean(test_success):.3f} ± {np.std(test_success, ddof=1):.3f}"
    # the rollouts-only run has its own rows, the evaluated group none of them
    gru = by_hand(0.2)
    assert rows["success (rollouts)"] == ["–", f"{gru['success']:.3f}"]
    assert rows["S_f - mean S (rollouts)"][1] == f"{gru['final_success'] - gru['success']:.3f}"
    assert rows["success: push-v3 (train)"][0] == "0.275 ± 0.035"  # (0.25, 0.3)
    assert "craft-s0 (evaluation, mean of the last 2)" in table


def test_compare_reads_a_report(runs, tmp_path):
    report_dir = tmp_path / "report"
    report_dir.mkdir()
    tasks = {"reach-v3": {"split": "train", "success": 0.9, "success_std": 0.1,
                          "return": 3000.0, "return_std": 50.0, "final_success": 1.0,
                          "final_return": 3100.0},
             "door-close-v3": {"split": "test", "success": 0.2, "success_std": 0.1,
                               "return": 800.0, "return_std": 90.0, "final_success": 0.5,
                               "final_return": 900.0}}
    averages = {k: v for k, v in tasks["reach-v3"].items() if k != "split"}
    report = {"tasks": tasks, "train": averages, "test": averages, "total": averages,
              "config": {"run": str(runs[0]), "variations": 2}}
    (report_dir / "report.json").write_text(json.dumps(report))
    table = compare_runs([report_dir / "report.json", runs[2]], tmp_path / "t.md")
    assert "| success: door-close-v3 (test) | 0.200 | – |" in table
    assert "| R_f - mean R (total) | 100.0 | – |" in table
    assert "report (report.json)" in table


def tiny_belief_run(path: Path) -> Path:
    """A pretraining-like run: config, metrics without frames, a tiny belief checkpoint."""
    torch.manual_seed(0)
    belief = build_belief("craft", state_dim=39, action_dim=4, **tiny_sizes("craft"))
    write_run(path, {"belief": "craft", "seed": 0}, [{"step": 1, "loss": 1.0}])
    tmp = new_checkpoint_dir(path, 1)
    save_belief(belief, tmp)
    publish_checkpoint(path, tmp, 1)
    return path


def test_belief_figures_from_a_dataset(runs, small_collection, tmp_path):
    belief_run = tiny_belief_run(tmp_path / "pre-craft")
    out = tmp_path / "figures"
    paths = plot_runs([*runs, belief_run], out, dataset=str(small_collection), variations=1)
    assert_pngs(paths, CURVES | {f"{f}-pre-craft.png" for f in LATENT})

    from pipelines.plots import PlotConfig, _load_dataset

    config = PlotConfig(runs=[belief_run], out=out, dataset=str(small_collection))
    record = load_runs([belief_run])[0]
    data = _load_dataset(config, [record])
    latents = dataset_latents(record, data, config)
    # 2 tasks x 1 meta-episode of 2 x 40 frames, the prior of each left out
    assert latents.mu.shape == (2 * 79, 5)
    assert sorted(latents.task_order) == ["push-v3", "reach-v3"]
    assert np.isfinite(latents.mu).all() and latents.mu.std() > 0


def test_the_pairwise_figure_of_a_wide_latent_shows_the_dimensions_that_tell_tasks_apart(
        tmp_path):
    from pipelines.latent_plots import Latents, plot_pairwise, spread_dims, task_colours

    rng = np.random.default_rng(0)
    order = ["a", "b", "c"]
    tasks = np.repeat(order, 40)
    mu = rng.normal(0, 0.1, (120, 16))
    for d, scale in ((2, 3.0), (7, 2.0), (9, 1.5), (11, 1.0), (14, 0.8)):
        mu[:, d] += scale * (np.searchsorted(order, tasks) - 1)
    latents = Latents(mu=mu, tasks=tasks, contexts=np.repeat(np.arange(6), 20),
                      task_order=order, source="hand-made")
    assert spread_dims(latents, 5) == [2, 7, 9, 11, 14]
    assert spread_dims(latents, 16) == list(range(16))
    path = plot_pairwise(latents, task_colours(order), tmp_path / "pairs.png", "wide")
    width, height = Image.open(path).size
    assert height < width  # 10 panels in 2 rows of 5, as a 5-dimensional latent's


def test_belief_figures_from_rollouts_of_a_finetune_run(tmp_path):
    from pipelines.rl.finetune import FinetuneConfig, finetune

    run = finetune(FinetuneConfig(
        out=tmp_path / "ft", belief="craft", belief_mode="scratch", benchmark="reach-v3",
        variations=2, frames=24, num_envs=1, episodes_per_meta=2, max_steps=12, workers=1,
        model=tiny_sizes("craft"), show_progress=False))
    from pipelines.plots import PlotConfig

    paths = make_plots(PlotConfig(runs=[run], out=tmp_path / "figures", variations=1,
                                  workers=1))
    # one update without evaluation: curves of the training rollouts, train panel only
    assert_pngs(paths, CURVES | {f"{f}-ft.png" for f in LATENT})


def test_bad_input_is_one_line_and_exit_2(runs, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    for command in (["plot", empty, "--out", tmp_path / "f"],
                    ["compare", empty, "--out", tmp_path / "t.md"],
                    ["plot", runs[0], "--out", tmp_path / "f", "--variations", "0"],
                    ["plot", runs[0], runs[0], "--out", tmp_path / "f"]):
        result = invoke_craft(*command)
        assert result.exit_code == 2, result.output
        assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1
    assert "no metrics.jsonl" in invoke_craft("plot", empty, "--out", tmp_path / "f").stderr
    with pytest.raises(ValueError, match="at least one run"):
        plot_runs([], tmp_path / "f")
    with pytest.raises(ValueError, match="at least one run"):
        compare_runs([], tmp_path / "t.md")
    # a pretraining run alone, without --dataset: nothing to roll out its belief with
    result = invoke_craft("plot", tiny_belief_run(tmp_path / "pre"), "--out", tmp_path / "f")
    assert result.exit_code == 2 and "--dataset" in result.stderr


def test_cli_writes_figures_and_table(runs, tmp_path):
    result = invoke_craft("compare", *runs, "--out", tmp_path / "table.md")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "table.md").read_text().startswith("| metric | craft (n=2) |")
    result = invoke_craft("plot", *runs[:2], "--out", tmp_path / "figures")
    assert result.exit_code == 0, result.output
    assert {p.name for p in (tmp_path / "figures").iterdir()} == CURVES


def test_trailing_mean_by_hand():
    from pipelines.plots import trailing_mean

    values = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert trailing_mean(values, 3).tolist() == [1.0, 1.5, 2.0, 3.0, 4.0]
    assert trailing_mean(values, 1).tolist() == values.tolist()
