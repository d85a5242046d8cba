"""A training run's directory: its config, metrics log and crash-safe checkpoints.

    RUN/config.json                 the run's settings (written at the start)
    RUN/metrics.jsonl               one JSON object per logged step
    RUN/tensorboard/                TensorBoard event files
    RUN/checkpoints/step-000500/    a complete checkpoint (written as .tmp-..., then renamed)
    RUN/checkpoints/last            symlink to the newest complete checkpoint (replaced
                                    atomically, so a kill never leaves a half-written `last`)
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

CHECKPOINTS = "checkpoints"
LAST = "last"


def write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def refuse_existing(run: Path, resume: bool) -> None:
    """A new run needs an empty or missing directory; ``--resume`` is how to continue one."""
    if run.exists() and any(run.iterdir()) and not resume:
        raise ValueError(f"{run} exists; pass --resume to continue that run, or choose "
                         "another --out")


def check_same_settings(run: Path, asked: dict, keys: tuple[str, ...],
                        before: dict | None = None) -> None:
    """Refuse to resume ``run`` with settings (``keys`` of its config.json) other than its own.

    ``before``: what a key that an older run's config.json lacks meant then (a setting added
    since, e.g. ``relabel`` False); for a table (a dict), what each of its keys meant. Both
    sides are compared as JSON holds them (a tuple asked equals the list saved)."""
    config = json.loads((Path(run) / "config.json").read_text())
    asked = json.loads(json.dumps(asked))
    before = json.loads(json.dumps(before or {}))
    saved = {k: config.get(k, before.get(k)) for k in keys}
    for k in keys:
        if isinstance(saved[k], dict) and isinstance(before.get(k), dict):
            saved[k] = {**before[k], **saved[k]}
    differing = [k for k in keys if saved[k] != asked[k]]
    if differing:
        shown = ", ".join(f"{k} {saved[k]!r} (asked {asked[k]!r})" for k in differing)
        raise ValueError(f"{run} was trained with other settings: {shown}")


def last_checkpoint(run: Path) -> Path | None:
    last = Path(run) / CHECKPOINTS / LAST
    return last.resolve() if last.exists() else None


def new_checkpoint_dir(run: Path, step: int) -> Path:
    """An empty directory to fill; :func:`publish_checkpoint` makes it the last one."""
    tmp = Path(run) / CHECKPOINTS / f".tmp-step-{step:07d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def publish_checkpoint(run: Path, tmp: Path, step: int, keep: int = 3) -> Path:
    checkpoints = Path(run) / CHECKPOINTS
    final = checkpoints / f"step-{step:07d}"
    shutil.rmtree(final, ignore_errors=True)
    os.rename(tmp, final)
    link = checkpoints / f".{LAST}.tmp"
    link.unlink(missing_ok=True)
    link.symlink_to(final.name)
    os.replace(link, checkpoints / LAST)
    steps = sorted(p for p in checkpoints.glob("step-*") if p.is_dir())
    for old in steps[:-keep]:
        shutil.rmtree(old)
    for stale in checkpoints.glob(".tmp-step-*"):  # from a run killed while saving
        shutil.rmtree(stale)
    return final


class MetricsLog:
    """``metrics.jsonl``, appended one line per logged step; on resume, lines past the
    checkpoint's step are dropped so the log reads as one uninterrupted run."""

    def __init__(self, path: Path, resume_step: int | None = None) -> None:
        self.path = Path(path)
        if resume_step is not None and self.path.exists():
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line)["step"] <= resume_step]
            self.path.write_text("".join(line + "\n" for line in kept))
        elif resume_step is None:
            self.path.write_text("")

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
