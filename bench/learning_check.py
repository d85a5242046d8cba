"""Does a pretrained belief help PPO adapt where only the reward reveals the task, and how much
of what a perfect belief would give does it give?

    python bench/learning_check.py --out runs/learning-check [--tasks reach-v3 push-v3]
        [--systems none oracle craft-frozen craft-finetune gru-frozen] [--ppo-seeds 0 1 2]
        [--frames 500000] [--ppo-preset craft] [--jobs 2] [--doc docs/learning_check.md]

ML1 tasks with the goal hidden (MetaWorld's ML benchmarks zero it in the observation), so a
policy can find it only through the rewards. For each task the script

1. collects scripted meta-episodes of the ML1 training variations (50, ``--episodes-per-meta``
   episodes of ``--max-steps``; action noise 0, 0.5, 1, 2, cycled) and uniform-random ones,
2. pretrains the beliefs the systems need (``BELIEFS``: each one's model type and extra
   flags) on both with ``craft pretrain``'s goal recipe,
3. trains every system of ``--systems`` for each of ``--ppo-seeds``, the same frames and
   environments for all, ``--jobs`` runs at a time (one core each): ``none`` (plain PPO on the
   state), ``oracle`` (the hidden goal in place of a belief: the ceiling), ``oracle-noise0.02``,
   ``oracle-noise0.05`` and ``oracle-noise0.1`` (the goal seen through an error of that std in
   metres, drawn once per meta-episode: the ceiling of a belief that precise), ``craft-frozen`` and
   ``gru-frozen`` (the pretrained beliefs, frozen), ``craft-finetune`` (pretrained, then its
   online ELBO), ``craft-lr1e-4-frozen`` (CRAFT pretrained at the step size that
   docs/belief_recipe.md found better for it), and ``craft-goal-frozen`` and
   ``gru-goal-frozen`` (pretrained with ``--goal-weight``: also decoding the training
   variations' hidden goal, then frozen), ``gru-goal-relabel-frozen`` and
   ``craft-goal-relabel-frozen`` (the same on relabelled collections, ``--relabel``), and
   ``gru-goal-relabel-agents-frozen`` and ``craft-goal-relabel-agents-frozen`` (the same with
   ``AGENT_DATA``'s collections added: meta-episodes that seed 0 of ``none`` and of
   ``gru-goal-relabel-frozen`` play, ``craft collect --policy RUN``; those runs train first),
   and ``craft-goal-relabel-agents2-frozen`` (a second round: also the meta-episodes of seed 0
   of ``craft-goal-relabel-agents-frozen``, the agent that acts on the first round's belief),
   and ``craft-goal-relabel-finetune`` and ``craft-goal-relabel-agents-finetune`` (the
   relabelled belief and the first round's, then their online ELBO on the agent's own
   meta-episodes, 2 updates per PPO update at ``lr=1e-4``: ``ONLINE_ELBO``), and
   ``craft-recipe-frozen`` and ``gru-recipe-frozen`` (the goal recipe's models of
   docs/belief_recipe.md as its section "Rewards on the symlog scale" left them, relabelled
   and goal-supervised, then frozen: ``RECIPE_FIELDS``), and ``craft-recipe-agents-frozen``
   and ``gru-recipe-agents-frozen`` (the same with the meta-episodes that seed 0 of ``none``
   and of ``gru-recipe-frozen`` play added), and ``craft-recipe-klprev-frozen`` (the recipe's
   CRAFT with its KL to the previous posterior instead of N(0, I)), and
   ``craft-recipe-smooth0.8-frozen`` and ``gru-recipe-smooth0.8-frozen`` (the recipe's
   beliefs, the policy reading their moving average over the meta-episode:
   ``--ppo belief_smoothing=0.8``), and ``craft-recipe-agents-smooth0.8-frozen`` and
   ``gru-recipe-agents-smooth0.8-frozen`` (the same for the beliefs pretrained with the
   agents' meta-episodes added), and ``craft-recipe-finetune`` (the recipe's CRAFT, then its
   online ELBO on the agent's own meta-episodes: ``ONLINE_ELBO``),
4. scores every run with ``craft evaluate --split test``: the ML1 test variations, goals never
   trained on, mean action, one meta-episode of n_H episodes per variation,
5. prints, and writes to ``OUT/learning_check.md`` (and ``--doc``), per task and system the
   mean and std over seeds of success, return, final-episode success S_f and return R_f,
   R_f - mean R and S_f - mean S, and ``gap closed`` = (system - none) / (oracle - none) on S_f;
   the same end points of the training curves (the last ``--tail`` updates); and the bars,
6. draws the learning curves with ``craft plot`` (mean and one-std band over seeds) into
   ``OUT/TASK/plots``.

Every step is skipped when its output exists, so the script resumes (a killed finetune run
continues with ``--resume``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from belief_recipe import paper_architecture

from pipelines.rl import oracle_label

REPO = Path(__file__).resolve().parents[1]
# the goal recipe's model fields (pipelines.pretrain.RECIPE_MODEL) as docs/belief_recipe.md's
# section "Rewards on the symlog scale" left them, named so that a later recipe leaves the rows
# that use them as they ran
RECIPE_FIELDS = {
    "craft": ["--model", "reward_state=true", "--model", "reward_embed_dim=256", "--model",
              "cross_kv=joint", "--model", "latent_dim=16", "--model", "reward_scale=symlog"],
    "gru": ["--model", "latent_dim=16", "--model", "reward_scale=symlog"],
}
# belief key -> (model type, extra `craft pretrain` flags); each is pretrained into
# OUT/TASK/pretrain-KEY with the goal recipe and these flags, each model with the paper's
# architecture in every field the flags do not name (CRAFT's reward tokens and memory, the
# latent's 5 dimensions, linear rewards: `paper_architecture`), as docs/learning_check.md's
# rows ran
BELIEFS = {
    # the paper's step size, CRAFT's default when docs/learning_check.md's craft rows ran
    "craft": ("craft", ["--lr", "1e-3"]),
    "gru": ("gru", []),
    # a smaller step size, which docs/belief_recipe.md measured to carry more of the goal
    "craft-lr1e-4": ("craft", ["--lr", "1e-4"]),
    # goal supervision: the belief also decodes the training variations' hidden goal
    # (privileged, pretraining only), weighted as the reward term; CRAFT at its default 1e-4
    "craft-goal": ("craft", ["--goal-weight", "10"]),
    "gru-goal": ("gru", ["--goal-weight", "10"]),
    # the same on BOReL's relabelled rewards: each meta-episode's states also come with the
    # rewards (and goal) of RELABEL other training variations, so the goal must be read from
    # the rewards, not from where the scripted arm went
    "gru-goal-relabel": ("gru", ["--goal-weight", "10", "--relabel"]),
    "craft-goal-relabel": ("craft", ["--goal-weight", "10", "--relabel"]),
    # the same, with the meta-episodes of trained agents added (AGENT_DATA): trajectories of
    # policies that have to find the goal, as the agent given the belief will play them
    "gru-goal-relabel-agents": ("gru", ["--goal-weight", "10", "--relabel"]),
    "craft-goal-relabel-agents": ("craft", ["--goal-weight", "10", "--relabel"]),
    # a second round, as DAgger's: also what the agent acting on the first round's belief plays
    "craft-goal-relabel-agents2": ("craft", ["--goal-weight", "10", "--relabel"]),
    # the goal recipe's models as docs/belief_recipe.md's section "Rewards on the symlog scale"
    # left them, every field named so that the rows rerun as they ran: CRAFT's reward tokens
    # with their state through 256 units and the joint memory, a 16-dimensional latent and
    # rewards on the symlog scale (the GRU: the latent and the scale)
    "craft-recipe": ("craft", ["--goal-weight", "10", "--relabel", *RECIPE_FIELDS["craft"]]),
    "gru-recipe": ("gru", ["--goal-weight", "10", "--relabel", *RECIPE_FIELDS["gru"]]),
    # the same, with the meta-episodes of trained agents added (AGENT_DATA), both models alike
    "craft-recipe-agents": ("craft", ["--goal-weight", "10", "--relabel",
                                      *RECIPE_FIELDS["craft"]]),
    "gru-recipe-agents": ("gru", ["--goal-weight", "10", "--relabel", *RECIPE_FIELDS["gru"]]),
    # CRAFT's belief moves from step to step several times more than the GRU's
    # (bench/belief_on_agent.py's mu_step): the KL to the previous posterior, VariBAD's,
    # charges each step for that move
    "craft-recipe-klprev": ("craft", ["--goal-weight", "10", "--relabel", *RECIPE_FIELDS["craft"],
                                      "--model", "kl_to=previous"]),
}
RELABEL = 4  # relabelled reward sequences per meta-episode in the relabelled collections
# belief key -> the systems whose AGENT_SEED runs each play a collection of their own
# (`craft collect --policy RUN`, relabelled, noised) that the belief also pretrains on; those
# runs are trained first (`depth`), so an agent's own belief may need agents' data too
AGENT_DATA = {"gru-goal-relabel-agents": ["none", "gru-goal-relabel-frozen"],
              "craft-goal-relabel-agents": ["none", "gru-goal-relabel-frozen"],
              "craft-goal-relabel-agents2": ["none", "gru-goal-relabel-frozen",
                                             "craft-goal-relabel-agents-frozen"],
              "craft-recipe-agents": ["none", "gru-recipe-frozen"],
              "gru-recipe-agents": ["none", "gru-recipe-frozen"]}
AGENT_SEED = 0
# the belief step's cache of every training run and evaluation, pinned so that the tables
# compare runs from hosts where `auto` would choose differently (and the runs from before
# `auto`, all bfloat16); `craft collect --policy RUN` steps its belief in float32. Since the
# fused CPU attention a bfloat16 step keeps its query in float32 (beliefs about 2e-3 nearer
# float32's), and since the fused CPU step (one kernel) every step sums in its own order
# (within 1e-6 in float32): a run or evaluation made before and one made after are not
# bit-identical
KV_DTYPE = ["--belief-kv-dtype", "bfloat16"]
AGENT_NOISE = "0,0.5,1"  # cycled over an agent collection's meta-episodes, on its mean action
# what the bars say of a belief system beside craft-frozen
BELIEF_NOTES = {"gru-frozen": "the same recipe", "craft-finetune": "then its online ELBO",
                "craft-lr1e-4-frozen": "pretrained at --lr 1e-4",
                "craft-goal-frozen": "pretrained with --goal-weight 10",
                "gru-goal-frozen": "pretrained with --goal-weight 10",
                "gru-goal-relabel-frozen": "pretrained with --goal-weight 10 --relabel",
                "craft-goal-relabel-frozen": "pretrained with --goal-weight 10 --relabel",
                "gru-goal-relabel-agents-frozen": "pretrained with --goal-weight 10 --relabel, "
                                                  "agents' meta-episodes added",
                "craft-goal-relabel-agents-frozen": "pretrained with --goal-weight 10 "
                                                    "--relabel, agents' meta-episodes added",
                "craft-goal-relabel-agents2-frozen": "the same, the first-round CRAFT "
                                                     "agent's meta-episodes also added",
                "craft-goal-relabel-finetune": "pretrained with --goal-weight 10 --relabel, "
                                               "then 2 online ELBO updates per PPO update",
                "craft-goal-relabel-agents-finetune": "the agents' belief, then 2 online ELBO "
                                                      "updates per PPO update",
                "craft-recipe-frozen": "the goal recipe's CRAFT of docs/belief_recipe.md, "
                                       "relabelled",
                "craft-recipe-finetune": "the goal recipe's CRAFT, then 2 online ELBO updates "
                                         "per PPO update",
                "gru-recipe-frozen": "the goal recipe's GRU of docs/belief_recipe.md, "
                                     "relabelled",
                "craft-recipe-agents-frozen": "the goal recipe's CRAFT, agents' meta-episodes "
                                              "added",
                "gru-recipe-agents-frozen": "the goal recipe's GRU, agents' meta-episodes "
                                            "added",
                "craft-recipe-klprev-frozen": "the goal recipe's CRAFT, its KL to the previous "
                                              "posterior",
                "craft-recipe-smooth0.8-frozen": "the goal recipe's CRAFT, read by the policy "
                                                 "as a moving average (a = 0.8)",
                "gru-recipe-smooth0.8-frozen": "the goal recipe's GRU, read by the policy as a "
                                               "moving average (a = 0.8)",
                "craft-recipe-agents-smooth0.8-frozen": "the goal recipe's CRAFT, agents' "
                                                        "meta-episodes added, read as a moving "
                                                        "average (a = 0.8)",
                "gru-recipe-agents-smooth0.8-frozen": "the goal recipe's GRU, agents' "
                                                      "meta-episodes added, read as a moving "
                                                      "average (a = 0.8)"}
# the finetuned goal-recipe beliefs' online ELBO: 2 updates per PPO update at the recipe's step
# size, not the paper's 10 at 1e-3, which would add about 16 s of one core to each of 208 updates
ONLINE_ELBO = ["--elbo", "updates=2", "--elbo", "lr=1e-4"]


def frozen(belief: str, smoothing: float = 0.0) -> tuple[list[str], str]:
    """A system that starts from ``belief`` (a ``BELIEFS`` key) and keeps it frozen; with
    ``smoothing``, its policy reads the belief's moving average (``belief_smoothing``)."""
    smoothed = ["--ppo", f"belief_smoothing={smoothing}"] if smoothing else []
    return ["--belief", BELIEFS[belief][0], "--belief-mode", "frozen", *smoothed], belief


# system -> (`craft finetune` flags, the belief key it starts from or None)
SYSTEMS = {
    "none": (["--belief", "none"], None),
    "oracle": (["--belief", "oracle"], None),
    # the goal seen through an error of this std (metres) per meta-episode: what a belief of
    # that precision could give (reach-v3's goals: std 0.058, 0.029, 0.072 m per axis)
    "oracle-noise0.02": (["--belief", "oracle", "--oracle-noise", "0.02"], None),
    "oracle-noise0.05": (["--belief", "oracle", "--oracle-noise", "0.05"], None),
    "oracle-noise0.1": (["--belief", "oracle", "--oracle-noise", "0.1"], None),
    "craft-frozen": frozen("craft"),
    "craft-finetune": (["--belief", "craft", "--belief-mode", "finetune"], "craft"),
    "gru-frozen": frozen("gru"),
    "craft-lr1e-4-frozen": frozen("craft-lr1e-4"),
    "craft-goal-frozen": frozen("craft-goal"),
    "gru-goal-frozen": frozen("gru-goal"),
    "gru-goal-relabel-frozen": frozen("gru-goal-relabel"),
    "craft-goal-relabel-frozen": frozen("craft-goal-relabel"),
    "gru-goal-relabel-agents-frozen": frozen("gru-goal-relabel-agents"),
    "craft-goal-relabel-agents-frozen": frozen("craft-goal-relabel-agents"),
    "craft-goal-relabel-agents2-frozen": frozen("craft-goal-relabel-agents2"),
    # the pretrained belief, then its online ELBO on the agent's own meta-episodes (goal
    # supervised, as pretrained; ONLINE_ELBO)
    "craft-goal-relabel-finetune": (["--belief", "craft", "--belief-mode", "finetune",
                                     *ONLINE_ELBO], "craft-goal-relabel"),
    "craft-goal-relabel-agents-finetune": (["--belief", "craft", "--belief-mode", "finetune",
                                            *ONLINE_ELBO], "craft-goal-relabel-agents"),
    "craft-recipe-frozen": frozen("craft-recipe"),
    # the goal recipe's CRAFT, then its online ELBO on the agent's own meta-episodes, which it
    # reads less well than the GRU's agent's (ONLINE_ELBO)
    "craft-recipe-finetune": (["--belief", "craft", "--belief-mode", "finetune", *ONLINE_ELBO],
                              "craft-recipe"),
    "gru-recipe-frozen": frozen("gru-recipe"),
    "craft-recipe-agents-frozen": frozen("craft-recipe-agents"),
    "gru-recipe-agents-frozen": frozen("gru-recipe-agents"),
    "craft-recipe-klprev-frozen": frozen("craft-recipe-klprev"),
    # the same beliefs, steadier: CRAFT's mean moves 2-3 times as far per step as the GRU's,
    # and a = 0.8 brings it to the GRU's step at the same goal R^2 (bench/belief_on_agent.py)
    "craft-recipe-smooth0.8-frozen": frozen("craft-recipe", smoothing=0.8),
    "gru-recipe-smooth0.8-frozen": frozen("gru-recipe", smoothing=0.8),
    "craft-recipe-agents-smooth0.8-frozen": frozen("craft-recipe-agents", smoothing=0.8),
    "gru-recipe-agents-smooth0.8-frozen": frozen("gru-recipe-agents", smoothing=0.8),
}
# the noisy oracles: system -> the std of their goal's error
ORACLE_NOISE = {s: float(flags[-1]) for s, (flags, _) in SYSTEMS.items()
                if "--oracle-noise" in flags}
ORACLES = {"oracle": 0.0, **ORACLE_NOISE}
# evaluate's figures (report["test"]) in the table's order
FIGURES = ("success", "return", "final_success", "final_return", "final_minus_mean_success",
           "final_minus_mean_return")
HEADS = ("success", "return", "S_f", "R_f", "S_f - mean S", "R_f - mean R")


def craft(*args, log: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = open(log, "a")  # noqa: SIM115 - the child keeps it; closed when the script ends
    return subprocess.Popen([sys.executable, "-m", "cli.main", *map(str, args)], cwd=REPO,
                            env=env, stdout=out, stderr=subprocess.STDOUT)


def run_all(commands: list[list], jobs: int, log: Path) -> None:
    """``craft`` commands, ``jobs`` at a time; stop at the first that fails."""
    pending, running = list(commands), []
    while pending or running:
        while pending and len(running) < jobs:
            running.append(craft(*pending.pop(0), log=log))
        time.sleep(1.0)
        for proc in [p for p in running if p.poll() is not None]:
            running.remove(proc)
            if proc.returncode != 0:
                for other in running:
                    other.terminate()
                raise SystemExit(f"craft {shlex.join(map(str, proc.args[3:]))} failed "
                                 f"({proc.returncode}); see {log}")


def records(run: Path) -> list[dict]:
    path = run / "metrics.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def finished(run: Path, frames: int) -> bool:
    rows = records(run)
    return bool(rows) and rows[-1]["frames"] >= frames


def end_points(run: Path, tail: int) -> dict:
    """The training curve's last ``tail`` updates (the agent's own sampled rollouts)."""
    last = records(run)[-tail:]
    mean = {k: float(np.mean([r[k] for r in last]))
            for k in ("success", "return", "final_success", "final_return")}
    mean["final_minus_mean_success"] = mean["final_success"] - mean["success"]
    mean["final_minus_mean_return"] = mean["final_return"] - mean["return"]
    return mean


def mean_std(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def table(rows: dict[str, list[dict]], systems: list[str]) -> list[str]:
    """Markdown: per system mean ± std over seeds of each figure, and the gap closed."""
    lines = ["| system | seeds | " + " | ".join(HEADS) + " | gap closed (S_f) |",
             "|---|---|" + "---|" * (len(HEADS) + 1)]
    means = {s: {f: mean_std([r[f] for r in rows[s]]) for f in FIGURES}
             for s in systems if rows.get(s)}
    for system in systems:
        if system not in means:
            continue
        cells = []
        for figure in FIGURES:
            m, sd = means[system][figure]
            digits = 1 if "return" in figure else 3
            sign = "+" if figure.startswith("final_minus") else ""
            cells.append(f"{m:{sign}.{digits}f} ± {sd:.{digits}f}")
        label = oracle_label(ORACLES[system]) if system in ORACLES else system
        lines.append(f"| {label} | {len(rows[system])} | " + " | ".join(cells)
                     + f" | {gap_closed(means, system)} |")
    return lines


def gap_closed(means: dict, system: str) -> str:
    if "none" not in means or "oracle" not in means:
        return "–"
    none, oracle = means["none"]["final_success"][0], means["oracle"]["final_success"][0]
    if abs(oracle - none) < 1e-9:
        return "– (no oracle gap)"
    return f"{(means[system]['final_success'][0] - none) / (oracle - none):+.2f}"


def bars(task: str, rows: dict[str, list[dict]]) -> list[str]:
    """The issue's bars on the held-out test variations, where the systems ran."""
    if not rows.get("none"):
        return []
    s_f = {s: np.mean([r["final_success"] for r in v]) for s, v in rows.items() if v}
    gap = s_f["oracle"] - s_f["none"] if "oracle" in s_f else float("nan")

    def closed(system: str) -> float:
        return (s_f[system] - s_f["none"]) / gap if abs(gap) > 1e-9 else float("nan")

    noisy = [f"- {task}: {oracle_label(ORACLE_NOISE[system])} S_f {s_f[system]:.3f}; gap closed "
             + (f"{closed(system):+.2f}" if "oracle" in s_f else "- (no oracle in this run)")
             for system in s_f if system in ORACLE_NOISE]
    lines = []
    if "craft-frozen" in s_f:
        lines.append(f"- {task}: craft-frozen S_f - none S_f = "
                     f"{s_f['craft-frozen'] - s_f['none']:+.3f} (bar >= +0.15 on reach-v3)")
        if "oracle" in s_f:
            lines.append(f"- {task}: oracle S_f - none S_f = {gap:+.3f}; gap closed by "
                         f"craft-frozen {closed('craft-frozen'):+.2f} (bar >= 0.5 on reach-v3)")
        craft_gain = [r["final_minus_mean_return"] for r in rows["craft-frozen"]]
        none_gain = [r["final_minus_mean_return"] for r in rows["none"]]
        above = all(c > n for c, n in zip(craft_gain, none_gain, strict=True))
        lines.append(f"- {task}: craft-frozen R_f - mean R per seed "
                     f"{', '.join(f'{g:+.1f}' for g in craft_gain)} (none: "
                     f"{', '.join(f'{g:+.1f}' for g in none_gain)}); > 0 on every seed: "
                     f"{all(g > 0 for g in craft_gain)}, above none's on every seed: {above}")
    lines += noisy
    for system in [s for s in rows if rows[s] and s in BELIEF_NOTES]:
        gains = ", ".join(f"{r['final_minus_mean_return']:+.1f}" for r in rows[system])
        against = (f" against craft-frozen {s_f['craft-frozen']:.3f} (same data and PPO; "
                   f"{BELIEF_NOTES[system]})" if "craft-frozen" in s_f
                   else f" ({BELIEF_NOTES[system]})")
        lines.append(f"- {task}: {system} S_f {s_f[system]:.3f}{against}; S_f - none S_f "
                     f"{s_f[system] - s_f['none']:+.3f}; gap closed "
                     + (f"{closed(system):+.2f}" if "oracle" in s_f else "-")
                     + f"; R_f - mean R per seed {gains}")
    return lines


def depth(system: str) -> int:
    """The rounds of agents' data under a system's belief: 0 for none. An agent collection
    needs its agent's run finished, so the runs train in stages of increasing depth."""
    belief = SYSTEMS[system][1]
    return 1 + max(map(depth, AGENT_DATA[belief])) if belief in AGENT_DATA else 0


def stages(systems: list[str], seeds: list[int]) -> list[list[tuple[str, int]]]:
    """The (system, seed) runs to train, the asked ones and the AGENT_SEED runs of every agent
    whose collection a belief of theirs pretrains on, grouped by ``depth``."""
    runs = [(s, seed) for seed in seeds for s in systems]
    todo = list(runs)
    while todo:
        system, _ = todo.pop()
        for agent in AGENT_DATA.get(SYSTEMS[system][1], []):
            if (agent, AGENT_SEED) not in runs:
                runs.append((agent, AGENT_SEED))
                todo.append((agent, AGENT_SEED))
    levels = sorted({depth(s) for s, _ in runs})
    return [[(s, seed) for s, seed in runs if depth(s) == level] for level in levels]


def run_dir(out: Path, system: str, seed: int, args) -> Path:
    return out / f"{system}-{args.ppo_preset}-s{seed}"


def agent_collection(out: Path, system: str, args) -> Path:
    return out / f"agent-{run_dir(out, system, AGENT_SEED, args).name}-relabel{RELABEL}"


def prepare(task: str, out: Path, systems: list[str], args, log: Path) -> dict[str, Path]:
    """The task's collections and pretrained beliefs that ``systems`` start from (each skipped
    once it exists); an agent collection (AGENT_DATA) needs its agent's run finished."""
    wanted = sorted({SYSTEMS[s][1] for s in systems} - {None})
    if not wanted:
        return {}
    shape = ["--episodes-per-meta", args.episodes_per_meta, "--max-steps", args.max_steps]

    def suffix(belief: str) -> str:
        """Which collections a belief pretrains on: the relabelled ones hold the same real
        frames (the same seeds) and RELABEL relabels."""
        return f"-relabel{RELABEL}" if "--relabel" in BELIEFS[belief][1] else ""

    collect = []
    for name in sorted({suffix(b) for b in wanted}):
        extra = ["--relabel", RELABEL] if name else []
        scripted, random = out / f"scripted{name}", out / f"random{name}"
        if not (scripted / "meta" / "info.json").exists():
            collect.append(["collect", scripted, "--benchmark", task, "--split", "train",
                            "--variations", 50, "--meta-episodes", 4, *shape, "--noise",
                            "0,0.5,1,2", "--workers", 1, "--seed", args.seed, "--quiet", *extra,
                            *(["--resume"] if scripted.exists() else [])])
        if not (random / "meta" / "info.json").exists():
            collect.append(["collect", random, "--benchmark", task, "--split", "train",
                            "--variations", 50, "--meta-episodes", 2, *shape, "--policy",
                            "random", "--workers", 1, "--seed", args.seed, "--quiet", *extra,
                            *(["--resume"] if random.exists() else [])])
    for system in sorted({a for b in wanted for a in AGENT_DATA.get(b, [])}):
        played = agent_collection(out, system, args)
        if not (played / "meta" / "info.json").exists():
            collect.append(["collect", played, "--benchmark", task, "--split", "train",
                            "--variations", 50, "--meta-episodes", 2, *shape, "--noise",
                            AGENT_NOISE, "--policy", run_dir(out, system, AGENT_SEED, args),
                            "--workers", 1, "--seed", args.seed, "--quiet",
                            "--relabel", RELABEL, *(["--resume"] if played.exists() else [])])
    run_all(collect, args.jobs, log)

    def data(belief: str) -> list[Path]:
        return [out / f"scripted{suffix(belief)}", out / f"random{suffix(belief)}",
                *[agent_collection(out, a, args) for a in AGENT_DATA.get(belief, [])]]

    beliefs = {b: out / f"pretrain-{b}" for b in wanted}
    run_all([["pretrain", *data(b), "--out", beliefs[b], "--belief", BELIEFS[b][0],
              "--steps", args.pretrain_steps, "--batch-size", 10, "--checkpoint-every", 100,
              "--seed", args.seed, "--quiet", *BELIEFS[b][1],
              *paper_architecture(*BELIEFS[b]),
              *(["--resume"] if beliefs[b].exists() else [])]
             for b in wanted if not (beliefs[b] / "eval.json").exists()], args.jobs, log)
    return beliefs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/learning-check"))
    parser.add_argument("--tasks", nargs="+", default=["reach-v3", "push-v3"])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=list(SYSTEMS))
    parser.add_argument("--ppo-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=500_000)
    parser.add_argument("--num-envs", type=int, default=4)
    parser.add_argument("--episodes-per-meta", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--pretrain-steps", type=int, default=800)
    parser.add_argument("--ppo-preset", default="sdvt", help="craft finetune --ppo preset=")
    parser.add_argument("--seed", type=int, default=0, help="of the data and the pretraining")
    parser.add_argument("--eval-variations", type=int, default=50,
                        help="ML1 test variations each run is scored on")
    parser.add_argument("--jobs", type=int, default=2, help="craft commands at a time")
    parser.add_argument("--tail", type=int, default=10, help="updates averaged at the end")
    parser.add_argument("--doc", type=Path, help="also write the result here")
    args = parser.parse_args()
    if args.episodes_per_meta < 3:
        parser.error("--episodes-per-meta must be at least 3: adaptation needs episodes after "
                     "the first")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    log = out / "log.txt"
    start = time.perf_counter()
    frames_per_update = args.num_envs * args.episodes_per_meta * args.max_steps
    frames = args.frames // frames_per_update * frames_per_update
    shape = ["--episodes-per-meta", args.episodes_per_meta, "--max-steps", args.max_steps]

    runs: dict[tuple[str, str, int], Path] = {}
    for task in args.tasks:
        for seed in args.ppo_seeds:
            for system in args.systems:
                runs[task, system, seed] = run_dir(out / task, system, seed, args)
        for stage in stages(args.systems, args.ppo_seeds):
            beliefs = prepare(task, out / task, sorted({s for s, _ in stage}), args, log)
            commands = []
            for system, seed in stage:
                run = run_dir(out / task, system, seed, args)
                if finished(run, frames):
                    continue
                flags, belief = SYSTEMS[system]
                commands.append([
                    "finetune", "--out", run, *flags,
                    *(["--belief-init", beliefs[belief]] if belief else []),
                    "--benchmark", task, "--frames", args.frames, "--num-envs", args.num_envs,
                    *shape, "--workers", 1, "--seed", seed, "--checkpoint-every", 10,
                    "--ppo", f"preset={args.ppo_preset}", "--quiet", *KV_DTYPE,
                    # a belief that learns online rebuilds its buffer from RUN/experience
                    *([] if "finetune" in flags else ["--no-experience"]),
                    *(["--resume"] if (run / "checkpoints" / "last").exists() else [])])
            run_all(commands, args.jobs, log)
        run_all([["evaluate", run, "--out", run / "eval-test", "--split", "test",
                  "--variations", args.eval_variations, "--workers", 1, "--num-envs", 10,
                  "--quiet", *KV_DTYPE]
                 for (t, _, _), run in runs.items()
                 if t == task and not (run / "eval-test" / "report.json").exists()],
                args.jobs, log)
        # drawn again whenever this invocation's runs differ from the ones last drawn (seeds
        # or systems added to an earlier invocation's folder)
        plots, task_runs = out / task / "plots", [r for (t, _, _), r in runs.items() if t == task]
        drawn = plots / "runs.json"
        if not drawn.exists() or json.loads(drawn.read_text()) != list(map(str, task_runs)):
            run_all([["plot", *task_runs, "--out", plots, "--variations", 2, "--workers", 1]],
                    1, log)
            drawn.write_text(json.dumps(list(map(str, task_runs))))

    command = "python bench/learning_check.py " + shlex.join(sys.argv[1:])
    lines = ["# Learning check: does the belief help the agent adapt?", "",
             f"`{command}`", "",
             f"ML1, the goal hidden; {args.num_envs} envs x {args.episodes_per_meta} episodes x "
             f"{args.max_steps} steps per meta-episode, {frames:,} frames per run, PPO preset "
             f"`{args.ppo_preset}`, PPO seeds {' '.join(map(str, args.ppo_seeds))} (data and "
             f"pretraining seed {args.seed}); beliefs pretrained with `craft pretrain`'s "
             f"goal recipe for {args.pretrain_steps} updates on the ML1 training variations "
             "(the flags each adds: `BELIEFS`). "
             f"This invocation: {time.perf_counter() - start:,.0f} s (it skips what an earlier "
             "one finished).", ""]
    summary: dict = {}
    for task in args.tasks:
        tested = {s: [json.loads((runs[task, s, seed] / "eval-test" / "report.json"
                                  ).read_text())["test"] for seed in args.ppo_seeds]
                  for s in args.systems}
        trained = {s: [end_points(runs[task, s, seed], args.tail) for seed in args.ppo_seeds]
                   for s in args.systems}
        summary[task] = {"test": tested, "training": trained}
        lines += [f"## {task}", "",
                  f"Held-out ML1 test variations ({args.eval_variations}, goals never trained "
                  "on), `craft evaluate --split test`: mean ± std over seeds.", "",
                  *table(tested, args.systems), "",
                  f"Training rollouts (sampled actions), the last {args.tail} updates:", "",
                  *table(trained, args.systems), "",
                  f"Curves: `{(out / task / 'plots').relative_to(out)}/` (`craft plot`).", ""]
    lines += ["## Bars", "", *[b for task in args.tasks
                               for b in bars(task, summary[task]["test"])], ""]
    text = "\n".join(lines)
    print(text)
    (out / "learning_check.md").write_text(text)
    (out / "result.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.doc:
        args.doc.write_text(text)


if __name__ == "__main__":
    main()
