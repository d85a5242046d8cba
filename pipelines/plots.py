"""``craft plot``: the paper's figures from run directories, as PNG files.

Learning curves (the paper's return, success, R_f - mean R and S_f - mean S figures), one line
per run against environment frames, train and test side by side:

- ``learning_return.png``, ``learning_success.png``: mean episode return and success rate;
- ``final_return_gain.png``, ``final_success_gain.png``: the last episode of a meta-episode
  against the mean of its n_H episodes, R_f - mean R and S_f - mean S (> 0: the agent gets
  better within the meta-episode, as a belief that accumulates evidence should make it).

The curves read the evaluation lines of ``metrics.jsonl`` (``eval_train_*``, ``eval_test_*``:
``craft finetune --eval-every``) where a run has them, else its training rollouts (``return``,
``success``, ...: train tasks only); the panel titles say which. Runs that differ only in their
seed (``pipelines.run_groups``) are drawn as their mean with a band of one standard deviation,
at the frames all of them logged; a colour stays with its group in every figure.

Belief figures (the paper's qualitative ones), for each run with a belief, named after it:

- ``latent_pairwise-RUN.png``: each pair of latent dimensions (10 panels for 5), the mean
  latent of every meta-episode (small dots) and of every task (large dots);
- ``latent_umap-RUN.png``: a 3-D UMAP projection of the latent means of every step, with one
  Gaussian ellipsoid (one standard deviation) per task;
- ``latent_heatmap-RUN.png``: the mean latent of each task, tasks x dimensions.

The latents are the belief's mean mu_t at each step t >= 1 of a meta-episode (t = 0 is the
prior, the same for every task). They are read either along the meta-episodes of a LeRobot
dataset (``dataset``: cheap) or by rolling out the run's frozen policy with its belief, with the
mean action, on ``variations`` meta-episodes of each train and test task.

    paths = plot_runs(["runs/craft-s0", "runs/craft-s1", "runs/gru-s0"], "figures",
                      dataset="runs/ml10", variations=2)
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from craft_data.features import OBS_STATE, REWARD
from pipelines.config_file import check_at_least
from pipelines.rl.checkpoints import ORACLE
from pipelines.run_groups import RunGroup, RunRecord, group_runs, load_runs
from pipelines.seen_tasks import collection_settings

DPI = 200
# (file stem, title, y label, key of the value, key subtracted from it or None)
CURVES = (
    ("learning_return", "Average return", "Return per episode (sum of rewards)", "return", None),
    ("learning_success", "Average success rate", "Success rate (share of episodes)", "success",
     None),
    ("final_return_gain", r"Final-episode return gain $R_f - \overline{R}$",
     r"$R_f - \overline{R}$ (return)", "final_return", "return"),
    ("final_success_gain", r"Final-episode success gain $S_f - \overline{S}$",
     r"$S_f - \overline{S}$ (success rate)", "final_success", "success"),
)
MAX_POINTS_PER_TASK = 400  # UMAP input per task: its cost grows with the points, not the tasks


@dataclass
class PlotConfig:
    runs: list[Path]
    out: Path
    dataset: str | None = None  # read beliefs along this dataset instead of rolling out
    variations: int = 2  # meta-episodes (variations) per task for the belief figures
    episodes_per_meta: int | None = None  # rollouts: n_H; None: the run's
    max_steps: int | None = None  # rollouts: H; None: the run's
    workers: int = 2  # rollouts: environment processes per task
    state_key: str = OBS_STATE
    reward_key: str = REWARD
    seed: int = 0  # rollouts' draws and the UMAP layout
    smooth: int = 1  # learning curves: trailing mean over this many logged points (1: raw)

    def __post_init__(self) -> None:
        self.runs = [Path(r) for r in self.runs]
        self.out = Path(self.out)
        if not self.runs:
            raise ValueError("give at least one run directory")
        check_at_least(self, ("variations", "workers", "smooth", "episodes_per_meta",
                              "max_steps"))
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"--out {self.out} exists and is not a directory")


def plot_runs(runs: Sequence[str | Path], out_dir: str | Path, **options) -> list[Path]:
    """Write every figure that ``runs`` allow into ``out_dir``; return the files written.

    options: the other fields of :class:`PlotConfig` (``dataset``, ``variations``, ...).
    """
    return make_plots(PlotConfig(runs=list(runs), out=Path(out_dir), **options))


def make_plots(config: PlotConfig) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")  # files only, no screen
    records = load_runs(config.runs)
    believers = [r for r in records if _has_belief(r)]
    if not any(r.has("frames") for r in records) and not believers:
        raise ValueError("nothing to plot: no run logged frames (a finetune run's "
                         "metrics.jsonl) and none has a belief checkpoint")
    for record in believers:  # refuse before drawing anything
        if config.dataset is None and not _has_policy(record):
            raise ValueError(f"{record.path} has a belief but no policy to roll out (a "
                             "pretraining run?): pass --dataset to read its beliefs on data")
    config.out.mkdir(parents=True, exist_ok=True)
    groups = group_runs([r for r in records if r.has("frames")])
    written = [path for curve in CURVES
               if (path := plot_curve(groups, config.out, *curve, smooth=config.smooth))]
    data = _load_dataset(config, believers) if config.dataset and believers else None
    for record in believers:
        latents = (dataset_latents(record, data, config) if data is not None
                   else rollout_latents(record, config))
        written += plot_latents(latents, record.name, config.out, config.seed)
    return written


# -- learning curves -----------------------------------------------------------------------------

def trailing_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of each point and the ``window - 1`` before it (fewer at the start)."""
    if window <= 1 or len(values) == 0:
        return values
    sums = np.cumsum(np.r_[0.0, values])
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (sums[1:] - sums[np.arange(1, len(values) + 1) - counts]) / counts


def _values(record: RunRecord, split: str, key: str, minus: str | None, smooth: int = 1
            ) -> tuple[np.ndarray, np.ndarray, bool]:
    """(frames, values, evaluated) of one curve of one run: evaluation lines where the run has
    them, else (train only) the training rollouts; ``smooth`` > 1 takes trailing means."""
    evaluated = record.has(f"eval_{split}_{key}")
    if evaluated:
        key, minus = f"eval_{split}_{key}", minus and f"eval_{split}_{minus}"
    elif split != "train":
        return np.zeros(0), np.zeros(0), False
    frames, values = record.series(key)
    if minus is not None:
        other_frames, other = record.series(minus)
        keep = np.isin(frames, other_frames)
        frames, values = frames[keep], values[keep] - other[np.isin(other_frames, frames)]
    return frames, trailing_mean(values, smooth), evaluated


def _group_curve(group: RunGroup, split: str, key: str, minus: str | None, smooth: int = 1):
    """(frames, mean, std or None, evaluated) over the group's runs at their common frames."""
    curves = [_values(r, split, key, minus, smooth) for r in group.runs]
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return None
    common = curves[0][0]
    for frames, _, _ in curves[1:]:
        common = np.intersect1d(common, frames)
    if len(curves) == 1 or not len(common):
        frames, values, evaluated = curves[0]
        return frames, values, None, evaluated
    stacked = np.stack([values[np.isin(frames, common)] for frames, values, _ in curves])
    return common, stacked.mean(0), stacked.std(0, ddof=1), all(c[2] for c in curves)


def group_colours(groups: Sequence[RunGroup]) -> dict[str, tuple]:
    import matplotlib

    palette = matplotlib.colormaps["tab10" if len(groups) <= 10 else "tab20"]
    return {g.label: palette(i % palette.N) for i, g in enumerate(groups)}


def plot_curve(groups: Sequence[RunGroup], out: Path, stem: str, title: str, ylabel: str,
               key: str, minus: str | None, smooth: int = 1) -> Path | None:
    """One figure, a panel per split that any run has data for; None if none has."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    colours = group_colours(groups)
    panels = {split: [(g, c) for g in groups
                      if (c := _group_curve(g, split, key, minus, smooth))]
              for split in ("train", "test")}
    panels = {split: lines for split, lines in panels.items() if lines}
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.3), squeeze=False,
                             sharey=True)
    legend: dict[str, object] = {}  # one entry per line label, over all panels
    for ax, (split, lines) in zip(axes[0], panels.items(), strict=True):
        sources = {"evaluation" if c[3] else "training rollouts" for _, c in lines}
        for group, (frames, mean, std, evaluated) in lines:
            label = group.label + (f" (mean ± std, n={len(group.runs)})"
                                   if std is not None else "")
            if len(sources) > 1 and not evaluated:  # say which lines are not evaluations
                label += " [training rollouts]"
            (line,) = ax.plot(frames, mean, color=colours[group.label], lw=1.6,
                              marker="o" if len(frames) < 15 else None, ms=3)
            legend.setdefault(label, line)
            if std is not None:
                ax.fill_between(frames, mean - std, mean + std, color=colours[group.label],
                                alpha=0.2, lw=0)
        ax.set_title(f"{split} tasks — {' and '.join(sorted(sources))}", fontsize=10)
        ax.set_xlabel("Environment frames (steps)")
        ax.xaxis.set_major_formatter(EngFormatter())
        ax.grid(alpha=0.3)
        if minus is not None:
            ax.axhline(0.0, color="0.4", lw=0.8, ls="--")
        if "success" in key and minus is None:
            ax.set_ylim(-0.02, 1.02)
    axes[0][0].set_ylabel(ylabel)
    rows = -(-len(legend) // 3)
    fig.legend(list(legend.values()), list(legend), loc="lower center", fontsize=8,
               ncol=min(3, len(legend)), frameon=False)
    fig.suptitle(title + (f" (trailing mean of {smooth} logged points)" if smooth > 1 else ""))
    fig.tight_layout(rect=(0, 0.05 + 0.045 * rows, 1, 1))
    path = out / f"{stem}.png"
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# -- beliefs -------------------------------------------------------------------------------------

@dataclass
class Latents:
    """Belief means along meta-episodes: one row per step t >= 1 (the prior left out)."""

    mu: np.ndarray  # (M, L)
    tasks: np.ndarray  # (M,) task of each row
    contexts: np.ndarray  # (M,) meta-episode of each row
    task_order: list[str]  # tasks as the figures list them: train tasks first
    source: str  # where the meta-episodes came from, for the titles
    test_tasks: frozenset[str] = frozenset()  # those of a benchmark's test split, where known


def _has_belief(record: RunRecord) -> bool:
    from pipelines.run_dir import last_checkpoint

    # an oracle's policy reads the goal: it has no belief to draw
    return record.config.get("belief", "none") not in ("none", ORACLE) and \
        last_checkpoint(record.path) is not None


def _has_policy(record: RunRecord) -> bool:
    from pipelines.rl.checkpoints import POLICY_WEIGHTS
    from pipelines.run_dir import last_checkpoint

    checkpoint = last_checkpoint(record.path)
    return checkpoint is not None and (checkpoint / POLICY_WEIGHTS).is_file()


def _load_dataset(config: PlotConfig, believers: list[RunRecord]):
    from craft_data.contexts import load_contexts
    from craft_model import load_belief

    with_actions = any(load_belief(r.path).uses_actions for r in believers)
    return load_contexts([config.dataset], state_key=config.state_key,
                         reward_key=config.reward_key, with_actions=with_actions)


def dataset_latents(record: RunRecord, data, config: PlotConfig) -> Latents:
    """The run's belief along the meta-episodes of the first ``config.variations`` variations
    of each task of ``data`` (a ``ContextData``)."""
    from craft_model import arrival_rewards, load_belief

    belief = load_belief(record.path)
    if data.state_dim != belief.config.state_dim:
        raise ValueError(f"{config.dataset}'s states have {data.state_dim} dimensions, the "
                         f"belief of {record.path} reads {belief.config.state_dim}")
    chosen: list[int] = []
    for task in sorted(set(data.context_tasks)):
        of_task = [c for c in range(data.num_contexts) if data.context_tasks[c] == task]
        groups = list(dict.fromkeys(int(data.context_groups[c]) for c in of_task))
        keep = set(groups[:config.variations])
        chosen += [c for c in of_task if int(data.context_groups[c]) in keep]
    mus, tasks, contexts = [], [], []
    with torch.no_grad():
        for c in chosen:
            start = data.context_starts[c]
            frames = slice(start, start + min(data.context_lengths[c],
                                              belief.config.max_context_len))
            states = torch.from_numpy(data.states[frames])[None]
            resets = torch.from_numpy(data.resets[frames])[None].clone()
            resets[:, 0] = True  # a context starts an episode, as the model reads it
            rewards = arrival_rewards(torch.from_numpy(data.next_rewards[frames])[None], resets)
            actions = (torch.from_numpy(data.actions[frames])[None]
                       if belief.uses_actions else None)
            mu, _ = belief.infer(states, rewards, resets, actions)
            mu = mu[0, 1:].double().numpy()
            mus.append(mu)
            tasks += [data.context_tasks[c]] * len(mu)
            contexts += [c] * len(mu)
    if not mus or not sum(len(m) for m in mus):
        raise ValueError(f"{config.dataset} has no meta-episode longer than one frame")
    recorded = collection_settings(config.dataset).get("tasks")
    splits = recorded if isinstance(recorded, dict) else {}
    test = frozenset(t for t in tasks if splits.get(t) == "test")
    order = sorted(set(tasks), key=lambda t: (t in test, t))
    return Latents(np.concatenate(mus), np.asarray(tasks), np.asarray(contexts), order,
                   f"{Path(str(config.dataset)).name}, {config.variations} variation(s) per task",
                   test)


def rollout_latents(record: RunRecord, config: PlotConfig) -> Latents:
    """Roll out the run's frozen policy and belief (mean action): ``config.variations``
    meta-episodes of each task of the run's benchmark, train and test split."""
    from craft_data.benchmarks import load_benchmark
    from craft_data.vector_env import MetaVectorEnv
    from pipelines.rl.checkpoints import load_policy
    from pipelines.rl.rollout import PolicyActor, play, torch_threads

    cfg = record.config
    benchmark = cfg.get("benchmark", "ML10")
    n_h = config.episodes_per_meta or cfg.get("episodes_per_meta", 10)
    horizon = config.max_steps or cfg.get("max_steps", 500)
    agent, belief = load_policy(record.path, torch.device("cpu"))
    latent_dim = belief.config.latent_dim
    splits = ("train",) if benchmark == "MT50" else ("train", "test")
    tasks_of = {split: load_benchmark(benchmark, split, config.variations,
                                      cfg.get("benchmark_seed", 0)) for split in splits}
    names = [t.name for split in splits for t in tasks_of[split]]
    mus, tasks, contexts, test = [], [], [], set()
    for split in splits:
        for task in tasks_of[split]:
            # ML1's test split is its one task again, on other variations
            label = task.name if names.count(task.name) == 1 else f"{task.name} ({split})"
            if split == "test":
                test.add(label)
            # one vector env per task: MetaVectorEnv draws each meta-episode's task at random
            with MetaVectorEnv([task], config.variations,
                               min(config.workers, config.variations), n_h, horizon,
                               config.seed) as venv, torch_threads(1), torch.no_grad():
                rollout = play(venv, PolicyActor(agent, belief, torch.device("cpu")))
            for k in range(config.variations):
                mu = rollout.beliefs[1:, k, :latent_dim].astype(np.float64)
                mus.append(mu)
                tasks += [label] * len(mu)
                contexts += [len(mus)] * len(mu)
    return Latents(np.concatenate(mus), np.asarray(tasks), np.asarray(contexts),
                   list(dict.fromkeys(tasks)),  # the benchmark's order, train split first
                   f"rollouts of the frozen policy, {config.variations} per task, "
                   f"n_H={n_h}, H={horizon}", frozenset(test))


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
    pairs = list(itertools.combinations(range(dims), 2))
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
    fig.suptitle(f"Mean latent per task (large) and per meta-episode (small), every pair of "
                 f"dimensions — {name}\n{latents.source}", fontsize=10)
    right = 1 - 2.3 / (2.6 * cols + 2.3)  # room for the task legend
    fig.tight_layout(rect=(0, 0, right, 1))
    _task_legend(fig, colours, right)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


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
