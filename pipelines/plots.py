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

Belief figures (the paper's qualitative ones, drawn by ``pipelines.latent_plots``), for each
run with a belief, named after it: ``latent_pairwise-RUN.png`` (each pair of latent
dimensions), ``latent_umap-RUN.png`` (a 3-D UMAP of the latent means, one 1-sigma ellipsoid per
task) and ``latent_heatmap-RUN.png`` (the mean latent of each task).

The latents are the belief's mean mu_t at each step t >= 1 of a meta-episode (t = 0 is the
prior, the same for every task). They are read either along the meta-episodes of a LeRobot
dataset (``dataset``: cheap) or by rolling out the run's frozen policy with its belief, with the
mean action, on ``variations`` meta-episodes of each train and test task.

    paths = plot_runs(["runs/craft-s0", "runs/craft-s1", "runs/gru-s0"], "figures",
                      dataset="runs/ml10", variations=2)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from craft_data.features import OBS_STATE, REWARD
from pipelines.config_file import check_at_least
from pipelines.latent_plots import DPI, Latents, plot_latents
from pipelines.rl import ORACLE
from pipelines.run_groups import RunGroup, RunRecord, group_runs, load_runs
from pipelines.seen_tasks import collection_settings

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
    # as many legend columns as the longest label leaves room for (about 15 characters of
    # 8-point text per inch), at most 3
    longest = max(len(label) for label in legend)
    ncol = max(1, min(3, len(legend), int(5.5 * len(panels) * 15 // (longest + 4))))
    rows = -(-len(legend) // ncol)
    fig.legend(list(legend.values()), list(legend), loc="lower center", fontsize=8,
               ncol=ncol, frameon=False)
    fig.suptitle(title + (f" (trailing mean of {smooth} logged points)" if smooth > 1 else ""))
    fig.tight_layout(rect=(0, 0.05 + 0.045 * rows, 1, 1))
    path = out / f"{stem}.png"
    fig.savefig(path, dpi=DPI, bbox_inches="tight")  # a legend wider than the axes stays in
    plt.close(fig)
    return path


# -- beliefs: the latent means -------------------------------------------------------------------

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
