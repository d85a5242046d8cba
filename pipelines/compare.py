"""``craft compare``: one markdown table of several runs, seeds of a configuration pooled.

Each run is summarised by the paper's metrics: return, success, final return R_f, final success
S_f, and the gains R_f - mean R and S_f - mean S (the last episode of a meta-episode against
the mean of its n_H episodes), with the success of each task. The numbers come from, in order
of preference:

1. the run's ``report.json`` (``craft evaluate``; a report directory or file may be given on
   its own): its ``train``, ``test`` and ``total`` averages and per-task success;
2. the evaluation lines of ``metrics.jsonl`` (``craft finetune --eval-every``): ``eval_train_*``
   and ``eval_test_*``, averaged over the last ``last`` evaluations;
3. otherwise the training rollouts' ``return``, ``success``, ... over the last ``last``
   updates, marked "(rollouts)".

Runs that differ only in their seed (``pipelines.run_groups``) form one column: the mean and
the sample standard deviation (n - 1) over the runs, with n in the header.

    table = compare_runs(["runs/craft-s0", "runs/craft-s1", "runs/gru-s0"], "table.md")
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipelines.run_groups import RunRecord, group_runs, load_runs, mean_std

DEFAULT_LAST = 5
# (row name, key in the logs and reports); the gains are computed from the two means
METRICS = (("return", "return"), ("success", "success"), ("final return R_f", "final_return"),
           ("final success S_f", "final_success"))
GAINS = (("R_f - mean R", "final_return", "return"), ("S_f - mean S", "final_success", "success"))


def _with_gains(values: dict[str, float]) -> dict[str, float]:
    """Row name -> value for the four metrics of one split, and the two gains."""
    rows = {name: values[key] for name, key in METRICS if values.get(key) is not None}
    for name, final, mean in GAINS:
        if values.get(final) is not None and values.get(mean) is not None:
            rows[name] = values[final] - values[mean]
    return rows


def _last_mean(records: list[dict], key: str, last: int) -> float | None:
    values = [r[key] for r in records if isinstance(r.get(key), int | float)]
    return float(np.mean(values[-last:])) if values else None


def _last_task_means(records: list[dict], key: str, last: int) -> dict[str, float]:
    tables = [r[key] for r in records if isinstance(r.get(key), dict)][-last:]
    per_task: dict[str, list[float]] = {}
    for table in tables:
        for task, value in table.items():
            if isinstance(value, int | float):
                per_task.setdefault(task, []).append(value)
    return {task: float(np.mean(v)) for task, v in per_task.items()}


def summarise_run(record: RunRecord, last: int = DEFAULT_LAST) -> tuple[dict[str, float], str]:
    """(row -> value, where the numbers come from) for one run, as the module docstring says."""
    rows: dict[str, float] = {}
    if record.report is not None:
        report = record.report
        for split in ("train", "test", "total"):
            if isinstance(report.get(split), dict):
                rows.update({f"{name} ({split})": v
                             for name, v in _with_gains(report[split]).items()})
        for task, values in sorted((report.get("tasks") or {}).items(),
                                   key=lambda item: (item[1].get("split", ""), item[0])):
            if values.get("success") is not None:
                split = values.get("split")
                rows[f"success: {task}" + (f" ({split})" if split else "")] = values["success"]
        return rows, "report.json"

    metrics = record.metrics
    evaluated = any(k.startswith("eval_train_") for r in metrics for k in r)
    if evaluated:
        for split in ("train", "test"):
            values = {key: _last_mean(metrics, f"eval_{split}_{key}", last) for _, key in METRICS}
            rows.update({f"{name} ({split})": v for name, v in _with_gains(values).items()})
        for split in ("train", "test"):
            for task, v in sorted(_last_task_means(metrics, f"eval_{split}_task_success",
                                                   last).items()):
                rows[f"success: {task} ({split})"] = v
        return rows, f"evaluation, mean of the last {last}"
    values = {key: _last_mean(metrics, key, last) for _, key in METRICS}
    rows.update({f"{name} (rollouts)": v for name, v in _with_gains(values).items()})
    for task, v in sorted(_last_task_means(metrics, "task_success", last).items()):
        rows[f"success: {task} (rollouts)"] = v
    return rows, f"training rollouts, mean of the last {last} updates"


def _format(row: str, mean: float, std: float | None, n: int, of: int) -> str:
    digits = 1 if "return" in row or "R_f" in row else 3  # returns in the hundreds, rates < 1
    cell = f"{mean:.{digits}f}" + ("" if std is None else f" ± {std:.{digits}f}")
    return cell if n == of else f"{cell} (n={n})"


def compare_runs(runs: Sequence[str | Path], out: str | Path | None = None,
                 last: int = DEFAULT_LAST) -> str:
    """The markdown comparison table of ``runs``; written to ``out`` when given.

    One column per group of seeds (mean ± sample std over its runs, n in the header), one row
    per metric and split, then the per-task success rows. A cell with fewer runs than its group
    (a metric some seeds lack) says its own n.
    """
    if last < 1:
        raise ValueError(f"--last must be at least 1, got {last}")
    records = load_runs(runs, need_metrics=False)
    groups = group_runs(records)
    summaries = {id(r): summarise_run(r, last) for r in records}
    order: list[str] = []  # rows in the order the runs name them, metrics before tasks
    for record in records:
        for row in summaries[id(record)][0]:
            if row not in order:
                order.append(row)
    order.sort(key=lambda row: row.startswith("success: "))  # stable: metrics first
    if not order:
        raise ValueError("none of these runs has a metric to compare (empty metrics.jsonl?)")

    header = ["metric", *(f"{g.label} (n={len(g.runs)})" for g in groups)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in order:
        cells = [row]
        for group in groups:
            values = [summaries[id(r)][0][row] for r in group.runs
                      if row in summaries[id(r)][0]]
            cells.append(_format(row, *mean_std(values), len(values), len(group.runs))
                         if values else "–")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Mean ± sample standard deviation (n - 1) over the runs of each column, which "
                 "differ only in their seed.")
    for group in groups:
        members = ", ".join(f"{r.name} ({summaries[id(r)][1]})" for r in group.runs)
        lines.append(f"- {group.label}: {members}")
    table = "\n".join(lines) + "\n"
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(table)
    return table
