"""Where a run's curves go: TensorBoard always, and Weights & Biases with ``--wandb``.

:func:`open_tracker` gives the object pretrain and finetune log through: ``add_scalar(name,
value, step)`` writes TensorBoard's event files and, with W&B on, the same name and value to
the W&B run, against the same step (W&B's ``global_step``, declared the step of every metric,
so a resumed run may log a step again). The W&B run's config is the run's ``config.json``; its
name is the run directory's; ``WANDB_PROJECT``, ``WANDB_ENTITY``, ``WANDB_MODE`` (``offline``)
and ``WANDB_DIR`` are W&B's own settings, read by W&B. A resumed run continues its W&B run (the
id is kept in ``RUN/wandb-run-id``).

W&B is the optional extra ``tracking`` (``pip install -e ".[tracking]"``); without it
``--wandb`` is refused before anything is written, saying how to install it.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any

WANDB_ID_FILE = "wandb-run-id"
STEP = "global_step"
INSTALL = ('--wandb needs Weights & Biases, the optional extra "tracking": '
           'pip install -e ".[tracking]" (or pip install wandb)')


def require_wandb() -> None:
    """Refuse ``--wandb`` where W&B is not installed (a ValueError: one line, exit code 2)."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ValueError(INSTALL) from None


def start_wandb(run: Path, resume: bool) -> Any:
    """The W&B run of run directory ``run``: a new one, or on ``resume`` the one it had."""
    import wandb

    run = Path(run)
    id_file = run / WANDB_ID_FILE
    run_id = id_file.read_text().strip() if resume and id_file.is_file() else None
    if run_id is None:
        run_id = secrets.token_hex(8)  # W&B's ids: letters and digits
        id_file.write_text(run_id + "\n")
    config_file = run / "config.json"
    config = json.loads(config_file.read_text()) if config_file.is_file() else {}
    session = wandb.init(id=run_id, resume="allow", name=run.name, config=config,
                         dir=os.environ.get("WANDB_DIR") or str(run))
    session.define_metric(STEP)
    session.define_metric("*", step_metric=STEP)
    return session


class Tracker:
    """TensorBoard's ``SummaryWriter`` interface (``add_scalar``, ``close``), mirrored to W&B.

    W&B gets one row per step: the values logged at one step go up together when the step
    changes (or at ``close``)."""

    def __init__(self, tensorboard_dir: Path, purge_step: int | None = None,
                 wandb_run: Any = None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.tensorboard = SummaryWriter(str(tensorboard_dir), purge_step=purge_step)
        self.wandb = wandb_run
        self._step: int | None = None
        self._pending: dict[str, float] = {}

    def add_scalar(self, name: str, value: float, step: int) -> None:
        self.tensorboard.add_scalar(name, value, step)
        if self.wandb is None:
            return
        if step != self._step:
            self._flush()
            self._step = step
        self._pending[name] = float(value)

    def _flush(self) -> None:
        if self._pending:
            self.wandb.log({**self._pending, STEP: self._step})
            self._pending = {}

    def close(self) -> None:
        self.tensorboard.close()
        if self.wandb is not None:
            self._flush()
            self.wandb.finish()


def open_tracker(run: Path, use_wandb: bool, purge_step: int | None = None) -> Tracker:
    """The tracker of run directory ``run`` (its ``tensorboard/``, and W&B if asked); call
    after ``config.json`` is written, which becomes the W&B config."""
    wandb_run = start_wandb(run, resume=purge_step is not None) if use_wandb else None
    return Tracker(Path(run) / "tensorboard", purge_step, wandb_run)


def report_scalars(report: dict) -> dict[str, float]:
    """``craft evaluate``'s report under the names ``craft finetune --eval-every`` gives
    TensorBoard (``eval_test_success``, ``eval_test_task_success/reach-v3``, ...), so that a
    final evaluation lines up with the training curves; plus ``eval_total_*``."""
    scalars: dict[str, float] = {}
    for split in ("train", "test", "total"):
        for metric, value in report.get(split, {}).items():
            scalars[f"eval_{split}_{metric}"] = float(value)
    for task, row in report.get("tasks", {}).items():
        name = task.removesuffix("/test")  # ML1's test variations: the task, in its split
        for metric in ("success", "return"):
            scalars[f"eval_{row['split']}_task_{metric}/{name}"] = float(row[metric])
    return scalars


def log_report(report_dir: Path, report: dict) -> None:
    """One W&B run for a ``craft evaluate`` REPORT_DIR: :func:`report_scalars` logged at the
    scored checkpoint's training frames (0 for a reference agent) and set as its summary."""
    session = start_wandb(report_dir, resume=False)
    scalars = report_scalars(report)
    session.log({**scalars, STEP: int(report.get("config", {}).get("trained_frames", 0))})
    session.summary.update(scalars)
    session.finish()
