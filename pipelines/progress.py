"""One progress bar for every long job: frames (or steps), episodes and their rate."""

from __future__ import annotations

import time

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class FrameProgress:
    """A rich progress bar over frames, also showing episodes and frames/s.

    >>> with FrameProgress(total_frames=10_000, episodes_per_item=2) as bar:
    ...     bar.advance(5_000)
    """

    def __init__(self, total_frames: int, done_frames: int = 0, episodes_per_item: int = 1,
                 enabled: bool = True, description: str = "") -> None:
        self.total_frames = total_frames
        self.frames = done_frames
        self.episodes_per_item = episodes_per_item
        self.items = 0
        self._start = time.perf_counter()
        self._start_frames = done_frames
        self._progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(),
            TextColumn("{task.completed:,.0f}/{task.total:,.0f} frames"),
            TextColumn("{task.fields[episodes]} episodes"),
            TextColumn("{task.fields[rate]:,.0f} frames/s"), TextColumn("{task.fields[metrics]}"),
            TimeElapsedColumn(), TimeRemainingColumn(), disable=not enabled,
        )
        self._task = self._progress.add_task(description, total=total_frames,
                                             completed=done_frames, episodes=0, rate=0.0,
                                             metrics="")

    def __enter__(self) -> FrameProgress:
        self._progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._progress.__exit__(*exc)

    def advance(self, frames: int, **metrics: float) -> None:
        """``frames`` more done; ``metrics`` (e.g. success=0.4) are shown beside the rate."""
        self.frames += frames
        self.items += 1
        elapsed = time.perf_counter() - self._start
        rate = (self.frames - self._start_frames) / elapsed if elapsed > 0 else 0.0
        shown = "  ".join(f"{k} {v:,.3g}" for k, v in metrics.items())
        self._progress.update(self._task, completed=self.frames,
                              episodes=self.items * self.episodes_per_item, rate=rate,
                              metrics=shown)


class StepProgress:
    """A rich progress bar over optimisation steps with a line of live metrics.

    >>> with StepProgress(total_steps=100, done_steps=20) as bar:
    ...     bar.advance(1, loss=0.3, tokens_per_s=5e3)
    """

    def __init__(self, total_steps: int, done_steps: int = 0, enabled: bool = True,
                 description: str = "") -> None:
        self._progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(),
            TextColumn("step {task.completed:,.0f}/{task.total:,.0f}"),
            TextColumn("{task.fields[metrics]}"), TimeElapsedColumn(), TimeRemainingColumn(),
            disable=not enabled,
        )
        self._task = self._progress.add_task(description, total=total_steps,
                                             completed=done_steps, metrics="")

    def __enter__(self) -> StepProgress:
        self._progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._progress.__exit__(*exc)

    def advance(self, steps: int = 1, **metrics: float) -> None:
        shown = "  ".join(f"{k} {v:,.4g}" for k, v in metrics.items())
        if metrics:
            self._progress.update(self._task, advance=steps, metrics=shown)
        else:
            self._progress.update(self._task, advance=steps)
