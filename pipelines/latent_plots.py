"""The belief figures of ``craft plot`` (the paper's qualitative ones), drawn from the latent
means that ``pipelines.plots`` reads, for one run, named after it:

- ``latent_pairwise-RUN.png``: each pair of latent dimensions (10 panels for 5; of a wider
  latent, the ``PAIRWISE_DIMS`` whose task means differ most), the mean latent of every
  meta-episode (small dots) and of every task (large dots);
- ``latent_umap-RUN.png``: a 3-D UMAP projection of the latent means of every step, with one
  Gaussian ellipsoid (one standard deviation) per task;
- ``latent_heatmap-RUN.png``: the mean latent of each task, tasks x dimensions.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DPI = 200  # every figure of craft plot, the learning curves' too
MAX_POINTS_PER_TASK = 400  # UMAP input per task: its cost grows with the points, not the tasks
# dimensions in the pairwise figure: 10 panels; a 16-dimensional latent's 120 would fill no page
PAIRWISE_DIMS = 5


@dataclass
class Latents:
    """Belief means along meta-episodes: one row per step t >= 1 (the prior left out)."""

    mu: np.ndarray  # (M, L)
    tasks: np.ndarray  # (M,) task of each row
    contexts: np.ndarray  # (M,) meta-episode of each row
    task_order: list[str]  # tasks as the figures list them: train tasks first
    source: str  # where the meta-episodes came from, for the titles
    test_tasks: frozenset[str] = frozenset()  # those of a benchmark's test split, where known


def task_colours(tasks: Sequence[str]) -> dict[str, tuple]:
    import matplotlib

    palette = matplotlib.colormaps["tab10" if len(tasks) <= 10 else "tab20"]
    return {t: palette(i % palette.N) for i, t in enumerate(tasks)}


def plot_latents(latents: Latents, name: str, out: Path, seed: int = 0) -> list[Path]:
    """The three belief figures of one run."""
    colours = task_colours(latents.task_order)
    paths = []
    if latents.mu.shape[1] >= 2:
        paths.append(plot_pairwise(latents, colours, out / f"latent_pairwise-{name}.png", name))
    paths.append(plot_umap(latents, colours, out / f"latent_umap-{name}.png", name, seed))
    paths.append(plot_heatmap(latents, out / f"latent_heatmap-{name}.png", name))
    return paths


def _task_legend(fig, colours: dict[str, tuple], left: float) -> None:
    """One legend of the tasks' colours, its left edge at ``left`` (figure fraction)."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="o", ls="", color=c, mec="k", mew=0.5, label=t)
               for t, c in colours.items()]
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(left, 0.5), fontsize=8,
               title="task", frameon=False)


def plot_pairwise(latents: Latents, colours: dict[str, tuple], path: Path, name: str) -> Path:
    import matplotlib.pyplot as plt

    dims = latents.mu.shape[1]
    shown = spread_dims(latents, PAIRWISE_DIMS)
    pairs = list(itertools.combinations(shown, 2))
    cols = min(5, len(pairs))
    rows = -(-len(pairs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols + 2.3, 2.5 * rows + 0.6),
                             squeeze=False)
    context_ids = np.unique(latents.contexts)
    context_means = np.stack([latents.mu[latents.contexts == c].mean(0) for c in context_ids])
    context_tasks = [latents.tasks[latents.contexts == c][0] for c in context_ids]
    for ax, (i, j) in zip(axes.flat, pairs, strict=False):
        for task in latents.task_order:
            here = [k for k, t in enumerate(context_tasks) if t == task]
            ax.scatter(context_means[here, i], context_means[here, j], s=8, alpha=0.5,
                       color=colours[task], lw=0)
            mean = latents.mu[latents.tasks == task].mean(0)
            ax.scatter(mean[i], mean[j], s=50, color=colours[task], edgecolors="k", lw=0.6)
        ax.set_xlabel(f"$z_{i + 1}$")
        ax.set_ylabel(f"$z_{j + 1}$")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(pairs):]:
        ax.set_visible(False)
    which = ("every pair of dimensions" if len(shown) == dims else
             f"each pair of the {len(shown)} of {dims} dimensions whose task means differ most")
    fig.suptitle(f"Mean latent per task (large) and per meta-episode (small), {which} — "
                 f"{name}\n{latents.source}", fontsize=10)
    right = 1 - 2.3 / (2.6 * cols + 2.3)  # room for the task legend
    fig.tight_layout(rect=(0, 0, right, 1))
    _task_legend(fig, colours, right)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def spread_dims(latents: Latents, k: int) -> list[int]:
    """The ``k`` latent dimensions (in index order) whose task means vary most across the tasks:
    the ones that tell tasks apart. All of them where there are no more than ``k``."""
    dims = latents.mu.shape[1]
    if dims <= k:
        return list(range(dims))
    means = np.stack([latents.mu[latents.tasks == t].mean(0) for t in latents.task_order])
    return sorted(np.argsort(-means.var(0), kind="stable")[:k].tolist())


def _subsample(latents: Latents, per_task: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    keep = []
    for task in latents.task_order:
        rows = np.flatnonzero(latents.tasks == task)
        keep.append(rng.choice(rows, per_task, replace=False) if len(rows) > per_task else rows)
    keep = np.concatenate(keep)
    return latents.mu[keep], latents.tasks[keep]


def umap_3d(points: np.ndarray, seed: int) -> np.ndarray:
    """A 3-D UMAP embedding of ``points`` (M, L); few points get fewer neighbours and a random
    initialisation (the spectral one needs more points than dimensions)."""
    import umap

    n = len(points)
    if n < 4:
        raise ValueError(f"a 3-D UMAP needs at least 4 latent points, got {n}")
    reducer = umap.UMAP(n_components=3, n_neighbors=max(2, min(15, n - 1)), min_dist=0.1,
                        random_state=seed, n_jobs=1,
                        init="spectral" if n > 20 else "random")
    return reducer.fit_transform(points)


def _ellipsoid(mean: np.ndarray, cov: np.ndarray, n: int = 20):
    """Surface (x, y, z) of the 1-sigma ellipsoid of a 3-D Gaussian."""
    values, vectors = np.linalg.eigh(cov + 1e-9 * np.eye(3))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])  # (3, ..)
    surface = np.tensordot(vectors * np.sqrt(np.maximum(values, 0.0)), sphere, axes=1)
    return [surface[k] + mean[k] for k in range(3)]


def plot_umap(latents: Latents, colours: dict[str, tuple], path: Path, name: str,
              seed: int = 0) -> Path:
    import matplotlib.pyplot as plt

    points, tasks = _subsample(latents, MAX_POINTS_PER_TASK, seed)
    embedded = umap_3d(points, seed)
    fig = plt.figure(figsize=(9.0, 6.5))
    ax = fig.add_subplot(projection="3d")
    for task in latents.task_order:
        here = embedded[tasks == task]
        if not len(here):
            continue
        ax.scatter(*here.T, s=5, alpha=0.4, color=colours[task], lw=0)
        cov = np.cov(here.T) if len(here) > 1 else np.zeros((3, 3))
        ax.plot_surface(*_ellipsoid(here.mean(0), cov), color=colours[task], alpha=0.3,
                        lw=0, shade=True)
    ax.set_xlabel("UMAP 1")
    ax.set_ylabel("UMAP 2")
    ax.set_zlabel("UMAP 3")
    ax.tick_params(labelsize=7)
    ax.set_title(f"3-D UMAP of the latent mean, one 1σ Gaussian ellipsoid per task — {name}\n"
                 f"{latents.source}", fontsize=10)
    fig.subplots_adjust(left=0.0, right=0.72, bottom=0.02, top=0.92)
    _task_legend(fig, colours, 0.73)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_heatmap(latents: Latents, path: Path, name: str) -> Path:
    import matplotlib.pyplot as plt

    means = np.stack([latents.mu[latents.tasks == t].mean(0) for t in latents.task_order])
    tasks, dims = means.shape
    fig, ax = plt.subplots(figsize=(1.1 * dims + 4.0, max(3.2, 0.42 * tasks + 1.8)))
    limit = float(np.abs(means).max()) or 1.0
    image = ax.imshow(means, cmap="RdBu_r", vmin=-limit, vmax=limit, aspect="auto")
    if tasks * dims <= 300:
        for (r, c), value in np.ndenumerate(means):
            ax.text(c, r, f"{value:.2f}", ha="center", va="center", fontsize=7,
                    color="w" if abs(value) > 0.6 * limit else "k")
    ax.set_xticks(range(dims), [f"$z_{d + 1}$" for d in range(dims)])
    ax.set_yticks(range(tasks), [t if t not in latents.test_tasks or t.endswith("(test)")
                                 else f"{t} (test)" for t in latents.task_order])
    first_test = [i for i, t in enumerate(latents.task_order) if t in latents.test_tasks]
    if first_test and first_test[0] > 0:  # train tasks above, test tasks below
        ax.axhline(first_test[0] - 0.5, color="k", lw=2)
    ax.set_xlabel("latent dimension")
    ax.set_ylabel("task")
    fig.colorbar(image, ax=ax, label=r"mean latent $\overline{\mu}$")
    ax.set_title(f"Mean belief per task — {name}\n{latents.source}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
