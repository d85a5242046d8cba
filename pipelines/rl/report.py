"""``report.md`` of ``craft evaluate``: the paper's two ML-10 tables with its CRAFT column
beside this evaluation's, the final-episode gains, and metaworld's own figures where asked."""

from __future__ import annotations

from pipelines.rl import oracle_label
from pipelines.rl.official import OfficialScale
from pipelines.seen_tasks import UNKNOWN

# The paper's CRAFT column, copied from its tables tab:meta-return and tab:meta-success
# (the ML-10 results; "±" as printed there). The test rows follow the paper's midrule.
PAPER_TASK_NAMES = {
    "reach-v3": "Reach", "push-v3": "Push", "pick-place-v3": "Pick-Place",
    "door-open-v3": "Door Open", "drawer-close-v3": "Drawer Close",
    "button-press-topdown-v3": "Button Press Topdown", "peg-insert-side-v3": "Peg Insert Side",
    "window-open-v3": "Window Open", "sweep-v3": "Sweep", "basketball-v3": "Basketball",
    "drawer-open-v3": "Drawer Open", "door-close-v3": "Door Close",
    "shelf-place-v3": "Shelf Place", "sweep-into-v3": "Sweep Into", "lever-pull-v3": "Lever Pull",
}
PAPER_CRAFT_RETURN = {
    "reach-v3": "3696.9 ± 136.0", "push-v3": "3000.2 ± 833.0",
    "pick-place-v3": "1528.7 ± 434.0", "door-open-v3": "3705.0 ± 770.4",
    "drawer-close-v3": "4734.1 ± 97.0", "button-press-topdown-v3": "2977.0 ± 620.2",
    "peg-insert-side-v3": "2455.5 ± 722.4", "window-open-v3": "3692.2 ± 833.5",
    "sweep-v3": "3332.7 ± 921.4", "basketball-v3": "2545.5 ± 781.8",
    "drawer-open-v3": "2143.4 ± 313.3", "door-close-v3": "791.0 ± 359.2",
    "shelf-place-v3": "409.9 ± 123.3", "sweep-into-v3": "893.2 ± 324.3",
    "lever-pull-v3": "346.7 ± 39.0",
    "train": "3166.8", "test": "916.82", "total": "2416.8",
}
PAPER_CRAFT_SUCCESS = {
    "reach-v3": "0.401 ± 0.073", "push-v3": "0.555 ± 0.158", "pick-place-v3": "0.394 ± 0.116",
    "door-open-v3": "0.798 ± 0.223", "drawer-close-v3": "1.000 ± 0.000",
    "button-press-topdown-v3": "0.918 ± 0.089", "peg-insert-side-v3": "0.530 ± 0.171",
    "window-open-v3": "0.821 ± 0.194", "sweep-v3": "0.774 ± 0.217",
    "basketball-v3": "0.664 ± 0.196",
    "drawer-open-v3": "0.428 ± 0.203", "door-close-v3": "0.200 ± 0.133",
    "shelf-place-v3": "0.007 ± 0.007", "sweep-into-v3": "0.303 ± 0.134",
    "lever-pull-v3": "0.007 ± 0.007",
    "train": "0.690", "test": "0.190", "total": "0.520",
}
AVERAGE_ROWS = {"train": "Train Avg.", "test": "Test Avg.", "total": "Total Avg."}


def _subject(config: dict) -> str:
    if config["agent"] == "policy":
        run = f"`{config['run']}` ({config.get('checkpoint', 'checkpoints/last')})"
        if config.get("oracle"):
            run += (f", **{oracle_label(config.get('oracle_noise', 0.0))}**: its policy reads "
                    "the hidden goal in place of a belief, an upper bound for research, not a "
                    "result")
        return run
    return {"scripted": "scripted policies shown the hidden goal (upper bound)",
            "random": "uniform random actions (lower bound)"}[config["agent"]]


def _acting(config: dict) -> str:
    if config["agent"] != "policy":
        return ""
    if config.get("oracle_noise"):
        return ("; mean action, the goal given at every step with an error drawn once per "
                "meta-episode")
    if config.get("oracle"):
        return "; mean action, the goal given at every step"
    return "; mean action, the belief carried over the meta-episode"


def _table(report: dict, metric: str, paper: dict[str, str], digits: int) -> list[str]:
    paper_column = report["config"]["benchmark"] == "ML10"
    head = "| Task | this evaluation |" + (" CRAFT, the paper's figures |" if paper_column else "")
    lines = [head, "|---|---|" + ("---|" if paper_column else "")]

    def cell(row: dict, with_std: bool) -> str:
        text = f"{row[metric]:.{digits}f}"
        return f"{text} ± {row[f'{metric}_std']:.{digits}f}" if with_std else text

    for split in ("train", "test"):
        rows = [(k, v) for k, v in report["tasks"].items() if v["split"] == split]
        if rows and split == "test" and "train" in report:
            lines.append("| *test tasks* | |" + (" |" if paper_column else ""))
        for key, row in rows:
            name = key.removesuffix("/test")
            label = PAPER_TASK_NAMES.get(name, name) + ("" if key == name else " (test)")
            line = f"| {label} | {cell(row, True)} |"
            lines.append(line + (f" {paper.get(key, '—')} |" if paper_column else ""))
    for split, label in AVERAGE_ROWS.items():
        if split in report:
            line = f"| **{label}** | {cell(report[split], False)} |"
            lines.append(line + (f" {paper[split]} |" if paper_column else ""))
    return lines


def held_out_lines(held_out: dict | None) -> list[str]:
    """What report.md's header says of the tasks the belief was trained on."""
    if held_out is None:
        return []
    if held_out["pretraining_tasks"] == UNKNOWN:
        return ["Belief: pretraining tasks unknown (its checkpoint has no record of them), so "
                "whether the test tasks were held out cannot be told.", ""]
    seen = held_out["seen_test_tasks"]
    if seen:
        return [f"**Not held out:** the belief was trained on the test task(s) "
                f"{', '.join(seen)} (scored with --allow-seen-tasks); their figures are no "
                "evidence of generalisation.", ""]
    return ["Belief: no test task scored here was in its training data.", ""]


def format_report(report: dict) -> str:
    """report.md: the paper's return and success tables, then the final-episode gains."""
    config = report["config"]
    lines = [
        f"# Evaluation on {config['benchmark']} ({config['split']})", "",
        f"Agent: {_subject(config)}. One meta-episode of n_H = {config['episodes_per_meta']} "
        f"episodes of H = {config['max_steps']} steps per variation, the first "
        f"{config['variations']} variations of each task (benchmark seed "
        f"{config['benchmark_seed']}, seed {config['seed']})"
        + _acting(config) + ". Cells: mean ± std over the variations.", ""]
    lines += held_out_lines(report.get("held_out"))
    if config["benchmark"] == "ML10":
        lines += ["The CRAFT column is the paper's figures (its tables *Return comparison* and "
                  "*Success rate comparison* on ML-10), for reference; they were not produced "
                  "here.", ""]
    lines += ["## Return", "", *_table(report, "return", PAPER_CRAFT_RETURN, 1), "",
              "## Success rate", "", *_table(report, "success", PAPER_CRAFT_SUCCESS, 3), "",
              "## Last episode against the meta-episode's mean", "",
              "| Task | R_f | R_f − mean R | S_f | S_f − mean S |", "|---|---|---|---|---|"]
    for key, row in report["tasks"].items():
        lines.append(f"| {key} | {row['final_return']:.1f} | "
                     f"{row['final_minus_mean_return']:+.1f} ± "
                     f"{row['final_minus_mean_return_std']:.1f} | {row['final_success']:.3f} | "
                     f"{row['final_minus_mean_success']:+.3f} ± "
                     f"{row['final_minus_mean_success_std']:.3f} |")
    for split, label in AVERAGE_ROWS.items():
        if split in report:
            row = report[split]
            lines.append(f"| **{label}** | {row['final_return']:.1f} | "
                         f"{row['final_minus_mean_return']:+.1f} | {row['final_success']:.3f} | "
                         f"{row['final_minus_mean_success']:+.3f} |")
    if "official" in report:
        official = report["official"]
        s = official["settings"]
        scale = OfficialScale(**{k: s[k] for k in OfficialScale.__dataclass_fields__ if k in s})
        lines += ["", "## metaworld.evaluation.metalearning_evaluation (test split)", "",
                  f"{s['num_evals']} evaluations x {s['meta_batch_size']} envs: "
                  f"{s['adaptation_episodes']} adaptation episodes, then "
                  f"{s['evaluation_episodes']} scored episodes that end at success (scored: "
                  f"{scale.scored()} of each context); episodes of at most "
                  f"{s['max_episode_steps']} steps.", "",
                  f"Success rate **{official['success']:.3f}**, mean return "
                  f"**{official['return']:.1f}**.", "", "| Task | success |", "|---|---|",
                  *[f"| {k} | {v:.3f} |" for k, v in official["task_success"].items()]]
    timing = report["timing"]
    lines += ["", f"{timing['frames']:,} frames in {timing['wall_s']:.1f} s "
              f"({timing['frames_per_s']:,.0f} frames/s).", ""]
    return "\n".join(lines)
