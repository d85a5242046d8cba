"""The belief recipe sweep: pretrain one belief per setting, probe it on held-out data, print
the bars' figures side by side.

Every setting pretrains on the same training collections (ML1 training variations) and is
probed on collections of the ML1 *test* variations, which no pretraining saw:

- ``noise1``: scripted, action noise 1.0, several tasks: goal R^2 of [s_p, mu_p] at p = H (the
  first frame of episode 2, the initial state again), the mean of the tasks' own figures;
- ``random``: random-policy meta-episodes (reach-v3): the same figure, where only the rewards
  tell the goal;
- ``noise0``: scripted, noise 0: ``reward_r2 - reward_r2_copy`` at every probed position inside
  an episode (its minimum), i.e. whether the decoder beats copying the last reward;
- ``active_dims`` on ``noise1`` at p = H.

The collections are made by ``craft collect`` (the commands are in ``docs/belief_recipe.md``).
Each setting writes its run to ``OUT/NAME`` and its probes to ``OUT/NAME/probe-*.json``; a
setting whose probes exist is read back, not rerun, so the sweep resumes.

    python bench/belief_recipe.py --train runs/sweep/train-scripted runs/sweep/train-random \\
      --noise1 runs/sweep/test-noise1 --random runs/sweep/test-random \\
      --noise0 runs/sweep/test-noise0 --out runs/sweep/recipe --horizon 150 --steps 1500 \\
      --settings paper,all-next-kl01 --parallel 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from craft_model import MODEL_TYPES
from pipelines.pretrain import RECIPE_MODEL

# name -> (belief, pretrain flags). "paper" is the paper's ELBO as `craft pretrain --recipe
# paper` trains it; the others change one lever at a time or combine the ones that helped.
# CRAFT's "recipe*" rows ran at the paper's step size, CRAFT's default before the sweep moved
# it to 1e-4 ("recipe-lr1e-4"): they keep it, so each row reruns as it ran. Today's default on a
# relabelled collection is "recipe-relabel-goal10-joint-rstate-wide-latent16-symlog" for CRAFT
# and "gru-recipe-relabel-goal10-latent16-symlog" for the GRU (`paper_architecture`).
AT_PAPER_LR = ["--lr", "1e-3"]
# the goal recipe's flags and CRAFT's reward tokens and memory, named in full (today's default
# on a relabelled collection, with a latent of 5 dimensions where 16 are today's)
JOINT_RSTATE_WIDE = ["--relabel", "--goal-weight", "10", "--model", "cross_kv=joint", "--model",
                     "reward_state=true", "--model", "reward_embed_dim=256"]
SETTINGS: dict[str, tuple[str, list[str]]] = {
    "paper": ("craft", ["--recipe", "paper"]),
    "decode-all": ("craft", ["--recipe", "paper", "--decode", "all"]),
    "all-kl001": ("craft", ["--recipe", "paper", "--decode", "all",
                            "--model", "beta_kl=0.01"]),
    "all-next": ("craft", ["--recipe", "paper", "--decode", "all",
                           "--model", "reward_decoder_next_state=true"]),
    "all-next-kl001": ("craft", ["--recipe", "paper", "--decode", "all", "--model",
                                 "reward_decoder_next_state=true", "--model", "beta_kl=0.01"]),
    "all-next-prev": ("craft", ["--recipe", "paper", "--decode", "all", "--model",
                                "reward_decoder_next_state=true", "--model", "kl_to=previous"]),
    "all-next-raw": ("craft", ["--recipe", "paper", "--decode", "all", "--model",
                               "reward_decoder_next_state=true", "--model",
                               "reward_targets=raw"]),
    "recipe": ("craft", AT_PAPER_LR),
    "recipe-relabel": ("craft", [*AT_PAPER_LR, "--relabel"]),
    "recipe-lr3e-4": ("craft", ["--lr", "3e-4"]),
    "recipe-lr1e-4": ("craft", ["--lr", "1e-4"]),
    "recipe-lr3e-5": ("craft", ["--lr", "3e-5"]),
    "recipe-2blocks": ("craft", ["--lr", "3e-4", "--model", "n_blocks=2"]),
    # a 16-dimensional latent instead of the paper's 5 (what ML-10's task identity needed)
    "recipe-lr1e-4-latent16": ("craft", ["--lr", "1e-4", "--model", "latent_dim=16"]),
    "recipe-warmup": ("craft", [*AT_PAPER_LR, "--lr-warmup", "100"]),
    "recipe-lr3e-4-warmup": ("craft", ["--lr", "3e-4", "--lr-warmup", "100"]),
    "recipe-joint": ("craft", [*AT_PAPER_LR, "--model", "cross_kv=joint"]),
    "recipe-joint-lr3e-4": ("craft", ["--lr", "3e-4", "--model", "cross_kv=joint"]),
    "recipe-joint-norope": ("craft", [*AT_PAPER_LR, "--model", "cross_kv=joint", "--model",
                                      "cross_rope=false"]),
    "gru-paper": ("gru", ["--recipe", "paper"]),
    "gru-recipe": ("gru", []),
    "gru-recipe-relabel": ("gru", ["--relabel"]),
    "gru-recipe-lr3e-4": ("gru", ["--lr", "3e-4"]),
    "gru-recipe-lr1e-4": ("gru", ["--lr", "1e-4"]),
    "gru-recipe-lr3e-3": ("gru", ["--lr", "3e-3"]),
    "gru-recipe-latent16": ("gru", ["--model", "latent_dim=16"]),
    # privileged goal supervision (--goal-weight): the belief also decodes the training
    # variations' hidden goal, weighted as the reward term
    "recipe-goal10": ("craft", ["--goal-weight", "10"]),
    "gru-recipe-goal10": ("gru", ["--goal-weight", "10"]),
    # ... on BOReL's relabelled rewards as well: the goal of a context must be read from its
    # rewards, since its states are shared with 4 other goals
    "recipe-relabel-goal10": ("craft", ["--relabel", "--goal-weight", "10"]),
    "gru-recipe-relabel-goal10": ("gru", ["--relabel", "--goal-weight", "10"]),
    # ... and one change more: a 16-dimensional latent; for CRAFT, also keys and values read
    # from states and rewards together, so that a head can look where rewards were high
    "recipe-relabel-goal10-latent16": ("craft", ["--relabel", "--goal-weight", "10", "--model",
                                                 "latent_dim=16"]),
    "gru-recipe-relabel-goal10-latent16": ("gru", ["--relabel", "--goal-weight", "10",
                                                   "--model", "latent_dim=16"]),
    "recipe-relabel-goal10-joint": ("craft", ["--relabel", "--goal-weight", "10", "--model",
                                              "cross_kv=joint"]),
    "recipe-relabel-goal10-joint-norope": ("craft", ["--relabel", "--goal-weight", "10",
                                                     "--model", "cross_kv=joint", "--model",
                                                     "cross_rope=false"]),
    "recipe-relabel-goal10-joint-lr3e-4": ("craft", ["--relabel", "--goal-weight", "10",
                                                     "--model", "cross_kv=joint", "--lr", "3e-4",
                                                     "--lr-warmup", "100"]),
    # two blocks per stack: a first cross-attention can mark where rewards rose before a
    # second reads there; reward tokens that carry their state, (rho_t, reset_t, s_t); and
    # twice the heads (each of half the size), twice the directions a layer can weigh by
    "recipe-relabel-goal10-joint-blocks2": ("craft", ["--relabel", "--goal-weight", "10",
                                                      "--model", "cross_kv=joint", "--model",
                                                      "n_blocks=2"]),
    "recipe-relabel-goal10-rstate": ("craft", ["--relabel", "--goal-weight", "10", "--model",
                                               "reward_state=true"]),
    "recipe-relabel-goal10-joint-heads8": ("craft", ["--relabel", "--goal-weight", "10",
                                                     "--model", "cross_kv=joint", "--model",
                                                     "n_heads=8"]),
    # dropout 0.2 (on the attention weights too): no head can rest on a single slot
    "recipe-relabel-goal10-joint-dropout0.2": ("craft", ["--relabel", "--goal-weight", "10",
                                                         "--model", "cross_kv=joint",
                                                         "--model", "dropout=0.2"]),
    # reward tokens that carry their state through a reward embedding as wide as the model
    # (its default 16 hidden units are the paper's for a 2-number token): products of a
    # reward and where it was earned, at every position, for the attention to average
    "recipe-relabel-goal10-rstate-wide": ("craft", ["--relabel", "--goal-weight", "10",
                                                    "--model", "reward_state=true",
                                                    "--model", "reward_embed_dim=256"]),
    "recipe-relabel-goal10-joint-rstate-wide": ("craft", JOINT_RSTATE_WIDE),
    # the same at larger step sizes: CRAFT's default of 1e-4 was measured with the paper's tokens
    "recipe-relabel-goal10-joint-rstate-wide-lr3e-4": ("craft", [*JOINT_RSTATE_WIDE, "--lr",
                                                                 "3e-4"]),
    "recipe-relabel-goal10-joint-rstate-wide-lr1e-3": ("craft", [*JOINT_RSTATE_WIDE,
                                                                 *AT_PAPER_LR]),
    # ... at 3e-4 with a 16-dimensional latent (what ML-10's task identity needed)
    "recipe-relabel-goal10-joint-rstate-wide-lr3e-4-latent16": ("craft", [
        *JOINT_RSTATE_WIDE, "--lr", "3e-4", "--model", "latent_dim=16"]),
    # ... and at the default 1e-4 (the measurement behind making 16 the recipe's default)
    "recipe-relabel-goal10-joint-rstate-wide-latent16": ("craft", [
        *JOINT_RSTATE_WIDE, "--model", "latent_dim=16"]),
    # the check draws as many scripted as random-policy windows, and scripted
    # meta-episodes pull a belief towards reading the states: the second DATASET (the
    # random-policy collection, as docs/belief_recipe.md orders them) weighed 3 to 1
    "recipe-relabel-goal10-joint-rstate-wide-latent16-random3": ("craft", [
        *JOINT_RSTATE_WIDE, "--model", "latent_dim=16", "--dataset-weights", "1,3"]),
    "recipe-relabel-goal10-joint-rstate-wide-latent16-random9": ("craft", [
        *JOINT_RSTATE_WIDE, "--model", "latent_dim=16", "--dataset-weights", "1,9"]),
    "gru-recipe-relabel-goal10-latent16-random3": ("gru", [
        "--relabel", "--goal-weight", "10", "--model", "latent_dim=16", "--dataset-weights",
        "1,3"]),
    # rewards read and decoded as sign(r) log(1 + |r|): one normalisation that suits a random
    # arm's rewards (about 1.4) and a scripted arm's (about 8.5) at once
    "recipe-relabel-goal10-joint-rstate-wide-latent16-symlog": ("craft", [
        *JOINT_RSTATE_WIDE, "--model", "latent_dim=16", "--model", "reward_scale=symlog"]),
    # ... at 3e-4, the step size that read more of a random arm on the linear scale
    "recipe-relabel-goal10-joint-rstate-wide-lr3e-4-latent16-symlog": ("craft", [
        *JOINT_RSTATE_WIDE, "--lr", "3e-4", "--model", "latent_dim=16", "--model",
        "reward_scale=symlog"]),
    "gru-recipe-relabel-goal10-latent16-symlog": ("gru", [
        "--relabel", "--goal-weight", "10", "--model", "latent_dim=16", "--model",
        "reward_scale=symlog"]),
    # the two halves of the last setting apart: the state in the paper's narrow embedding,
    # and the wide embedding of the paper's (rho_t, reset_t)
    "recipe-relabel-goal10-joint-rstate": ("craft", ["--relabel", "--goal-weight", "10",
                                                     "--model", "cross_kv=joint",
                                                     "--model", "reward_state=true"]),
    "recipe-relabel-goal10-joint-wide": ("craft", ["--relabel", "--goal-weight", "10",
                                                   "--model", "cross_kv=joint",
                                                   "--model", "reward_embed_dim=256"]),
    "varibad": ("varibad", ["--recipe", "paper"]),
    "varibad-recipe": ("varibad", []),
    # VariBAD with the goal recipe's relabels, goal supervision and latent, on either scale
    "varibad-recipe-relabel-goal10-latent16": ("varibad", [
        "--relabel", "--goal-weight", "10", "--model", "latent_dim=16"]),
    "varibad-recipe-relabel-goal10-latent16-symlog": ("varibad", [
        "--relabel", "--goal-weight", "10", "--model", "latent_dim=16", "--model",
        "reward_scale=symlog"]),
}


def probe_positions(horizon: int) -> list[int]:
    """Inside episode 1, its end, the first frames of episode 2 (p = H, H + 1), inside 2."""
    H = horizon
    return sorted({2, 10, H // 3, 2 * H // 3, H - 1, H, H + 1, H + H // 2, 2 * H - 1})


def paper_architecture(belief: str, flags: list[str]) -> list[str]:
    """``--model`` flags that set each field the goal recipe sets for ``belief``'s model
    (``RECIPE_MODEL``: its architecture, its latent's size, its rewards' scale) that ``flags``
    leave unnamed to the paper's value (the model config's default)."""
    named = {flags[i + 1].partition("=")[0] for i, f in enumerate(flags[:-1]) if f == "--model"}
    paper = {f.name: f.default for f in dataclasses.fields(MODEL_TYPES[belief][0])}
    out = []
    for key in RECIPE_MODEL["goal"].get(belief, {}):
        if key not in named:
            value = paper[key]
            out += ["--model", f"{key}={value if isinstance(value, str) else json.dumps(value)}"]
    return out


def run_setting(name: str, args: argparse.Namespace) -> dict:
    run = args.out / name
    belief, flags = SETTINGS[name]
    craft = [sys.executable, "-m", "cli.main"]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    # each row as it ran: no relabels and no goal supervision unless its flags name them (craft
    # pretrain's defaults turn both on where the collections carry relabels), and each model
    # with the paper's architecture (CRAFT's reward tokens and memory, the latent's size) where
    # its flags do not name the goal recipe's, which came after most rows ran
    flags = [*flags, *([] if "--relabel" in flags else ["--no-relabel"]),
             *([] if "--goal-weight" in flags else ["--goal-weight", "0"]),
             *paper_architecture(belief, flags)]
    tick = time.perf_counter()
    if not (run / "eval.json").exists():
        subprocess.run([*craft, "pretrain", *map(str, args.train), "--out", str(run),
                        "--belief", belief, "--steps", str(args.steps), "--batch-size",
                        str(args.batch_size), "--seed", str(args.seed), "--checkpoint-every",
                        str(args.steps), "--device", "cpu", "--quiet", "--resume", *flags],
                       check=True, env=env)
    pretrain_s = time.perf_counter() - tick
    positions = ",".join(map(str, probe_positions(args.horizon)))
    probes = {}
    for key in ("noise1", "random", "noise0"):
        dataset = getattr(args, key)
        if dataset is None:
            continue
        path = run / f"probe-{key}.json"
        if not path.exists():
            out = subprocess.run([*craft, "probe", str(run), str(dataset), "--json",
                                  "--positions", positions], check=True, env=env,
                                 capture_output=True, text=True).stdout
            path.write_text(out)
        probes[key] = json.loads(path.read_text())
    timing = run / "wall_s.json"
    if not timing.exists():
        timing.write_text(json.dumps({"pretrain_s": pretrain_s}))
    return {"name": name, "belief": belief, "flags": flags, "probes": probes,
            "wall_s": json.loads(timing.read_text())["pretrain_s"]}


def _at(figures: dict | None, p: int):
    return None if figures is None else figures.get(str(p), figures.get(p))


def bar_figures(result: dict, horizon: int) -> dict:
    """The figures the bars are about, from one setting's probes."""
    H, out = horizon, {}
    noise1 = result["probes"].get("noise1")
    if noise1:
        joints = [_at(t["goal_r2_joint"], H) for t in noise1["per_task"].values()]
        joints = [j for j in joints if j is not None]
        out["noise1_joint_H"] = sum(joints) / len(joints) if joints else None
        out["noise1_gain_H"] = _at(noise1["goal_gain"], H)
        out["active_dims_H"] = _at(noise1["active_dims"], H)
        out["noise1_per_task_joint_H"] = {k: _at(t["goal_r2_joint"], H)
                                          for k, t in noise1["per_task"].items()}
    rand = result["probes"].get("random")
    if rand:
        out["random_joint_H"] = _at(rand["goal_r2_joint"], H)
        out["random_state_H"] = _at(rand["goal_r2_state"], H)
        out["random_active_dims_H"] = _at(rand["active_dims"], H)
    noise0 = result["probes"].get("noise0")
    if noise0:
        gains = []
        for p in noise0["positions"]:
            r2, copy = _at(noise0["reward_r2"], p), _at(noise0["reward_r2_copy"], p)
            if r2 is not None and copy is not None:
                gains.append(r2 - copy)
        out["noise0_reward_gain_min"] = min(gains) if gains else None
        out["noise0_reward_gain_mean"] = sum(gains) / len(gains) if gains else None
    return out


def fmt(value) -> str:
    return "-" if value is None else (f"{value:d}" if isinstance(value, int) else f"{value:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", type=Path, nargs="+", required=True)
    parser.add_argument("--noise1", type=Path)
    parser.add_argument("--random", type=Path)
    parser.add_argument("--noise0", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--horizon", type=int, required=True, help="H, steps per episode")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per setting")
    parser.add_argument("--parallel", type=int, default=1, help="settings run at once")
    parser.add_argument("--settings", default=",".join(SETTINGS))
    args = parser.parse_args()
    names = args.settings.split(",")
    unknown = sorted(set(names) - set(SETTINGS))
    if unknown:
        parser.error(f"unknown settings {unknown}; known: {', '.join(SETTINGS)}")
    args.out.mkdir(parents=True, exist_ok=True)

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(args.parallel) as pool:
        results = list(pool.map(lambda n: run_setting(n, args), names))
    columns = ("noise1_joint_H", "random_joint_H", "random_state_H", "noise0_reward_gain_min",
               "active_dims_H", "noise1_gain_H")
    header = ["setting", "belief", *columns, "pretrain_s"]
    rows = [header]
    summary = {}
    for result in results:
        figures = bar_figures(result, args.horizon)
        summary[result["name"]] = {**figures, "flags": result["flags"],
                                   "wall_s": result["wall_s"]}
        rows.append([result["name"], result["belief"], *(fmt(figures.get(c)) for c in columns),
                     f"{result['wall_s']:.0f}"])
    widths = [max(len(r[j]) for r in rows) for j in range(len(header))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
