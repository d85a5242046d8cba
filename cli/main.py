"""The ``craft`` command line: each command builds a config and calls a pipeline.

Errors in what the user asked for print one line and exit with code 2, without a traceback.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    name="craft", no_args_is_help=True, add_completion=False,
    help="CRAFT: action-free task inference for meta-RL, pretrained offline on LeRobot data.",
)

def fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def run_or_fail[T](call: Callable[[], T]) -> T:
    """Run a pipeline call; a ValueError (bad input) becomes one line and exit code 2."""
    try:
        return call()
    except ValueError as e:
        fail(str(e))


def parse_floats(text: str, option: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        fail(f"{option} takes comma-separated numbers, got {text!r}")


RayAddress = Annotated[str | None, typer.Option(
    help="With --backend ray: auto or HOST:PORT of a cluster (default: a local instance).")]
# finetune's and evaluate's environment workers
StepGroups = Annotated[int, typer.Option(
    help="Groups of environments whose steps overlap, so that the environments and this process "
         "do not wait for each other (1: all in lockstep; see docs/scaling.md for when 2 "
         "pays).")]
EnvBackend = Annotated[str, typer.Option(
    help="Environment workers: local processes, or ray actors (the learner stays here).")]
AllowSeenTasks = Annotated[bool, typer.Option(
    help="Score test tasks the belief was trained on (refused otherwise); the report says "
         "so.")]
CONFIG_HELP = ("TOML file of these options (its [{0}] table, as in configs/paper_ml10.toml); "
               "flags given override it.")
# pretrain, finetune, evaluate: the optional extra "tracking"
UseWandb = Annotated[bool, typer.Option(
    "--wandb", help="Also log to Weights & Biases what TensorBoard gets, config.json as the "
                    "config (WANDB_PROJECT, WANDB_MODE=offline, ...; needs the extra tracking).")]
# collect, pretrain, finetune, evaluate
Quiet = Annotated[bool, typer.Option(help="No progress bar.")]
# pretrain, probe, export-mcap: the dataset columns a belief reads
StateKey = Annotated[str, typer.Option(help="Column holding the state.")]
RewardKey = Annotated[str, typer.Option(help="Column holding the reward.")]
# finetune, evaluate (pretrain's adds torchrun; export-mcap's runs only the belief, on cpu)
Device = Annotated[str, typer.Option(help="auto, cpu or cuda[:N].")]
BeliefKvDtype = Annotated[str, typer.Option(
    help="auto, bfloat16 or float32: the keys and values the belief step caches. auto times "
         "a CRAFT step with both here and takes the faster (bfloat16 on CUDA); give one for "
         "the same numbers on every machine.")]
# The defaults stay in the signatures, as literals: taking them from the config dataclasses
# would import the pipelines (torch, MetaWorld: seconds) before every command, --help included.
# tests/test_cli_defaults.py holds each equal to its dataclass field's.


def given_options(ctx: typer.Context, config_file: Path | None, values: dict,
                  params: dict[str, str] | None = None) -> dict:
    """The options to lay over a ``--config`` file: with a file, only the flags given on the
    command line (a default must not override the file); without one, all of them. ``params``
    names the CLI parameter of a config field where the two differ."""
    from click.core import ParameterSource

    if config_file is None:
        return dict(values)
    params = params or {}
    return {k: v for k, v in values.items()
            if ctx.get_parameter_source(params.get(k, k)) in (ParameterSource.COMMANDLINE,
                                                               ParameterSource.ENVIRONMENT)}


@app.command()
def collect(
    ctx: typer.Context,
    out: Annotated[Path, typer.Argument(help="Output directory (a new LeRobot dataset).")],
    benchmark: Annotated[str, typer.Option(
        help="ML10, ML45, MT50, a task name such as reach-v3 (ML1), or task names joined by ','."
    )] = "ML10",
    split: Annotated[str, typer.Option(
        help="train (default: test tasks stay out of pretraining), test or all.")] = "train",
    variations: Annotated[int, typer.Option(help="First N of the 50 variations per task.")] = 50,
    meta_episodes: Annotated[int, typer.Option(help="Meta-episodes per variation.")] = 1,
    episodes_per_meta: Annotated[int, typer.Option(
        help="n_H: consecutive episodes on one variation.")] = 10,
    max_steps: Annotated[int, typer.Option(help="Steps per episode.")] = 500,
    noise: Annotated[str, typer.Option(
        help="Action-noise std, comma-separated; meta-episodes cycle through the list.")] = "0.0",
    policy: Annotated[str, typer.Option(
        help="scripted (sees the true goal), random, or a craft finetune run: its agent's mean "
             "action (and frozen belief), to which --noise is added.")] = "scripted",
    actions: Annotated[bool, typer.Option("--actions/--no-actions",
                                          help="Record the action column.")] = True,
    workers: Annotated[int, typer.Option(help="Simulation processes.")] = 2,
    seed: Annotated[int, typer.Option(help="Seed of the variations, noise and resets.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted collection.")] = False,
    commit_every: Annotated[int, typer.Option(
        help="Frames between durable commits (what a kill costs in re-writing).")] = 100_000,
    backend: Annotated[str, typer.Option(
        help="local (worker processes) or ray (shards of meta-episodes as Ray tasks).")] =
        "local",
    ray_address: RayAddress = None,
    relabel: Annotated[int, typer.Option(
        help="K: also record each step's reward under the goals of K other variations of its "
             "task and split (BOReL's reward relabelling; 0: off).")] = 0,
    config: Annotated[Path | None, typer.Option(help=CONFIG_HELP.format("collect"))] = None,
    quiet: Quiet = False,
) -> None:
    """Run MetaWorld's scripted policies and store action-free meta-episodes as LeRobot data."""
    from pipelines.collect import CollectConfig
    from pipelines.collect import collect as run_collect
    from pipelines.config_file import merge_options

    values = dict(
        out=out, benchmark=benchmark, split=split, variations=variations,
        meta_episodes=meta_episodes, episodes_per_meta=episodes_per_meta, max_steps=max_steps,
        noise=parse_floats(noise, "--noise"), policy=policy, record_actions=actions,
        workers=workers, seed=seed, resume=resume, commit_every_frames=commit_every,
        backend=backend, ray_address=ray_address, relabel=relabel)
    given = given_options(ctx, config, values, {"record_actions": "actions",
                                                 "commit_every_frames": "commit_every"})
    file_config = config
    config = run_or_fail(lambda: merge_options("collect", CollectConfig, given, file_config))
    try:
        result = run_or_fail(lambda: run_collect(config, show_progress=not quiet))
    except KeyboardInterrupt:
        typer.echo(f"interrupted; resume with: craft collect {out} {config.flags()} --resume"
                   f"{config.backend_flags()}", err=True)
        raise typer.Exit(130) from None
    if result.meta_episodes == 0:
        typer.echo(f"{out} is already complete")
    else:
        typer.echo(f"wrote {result.meta_episodes} meta-episodes, {result.frames:,} frames to "
                   f"{out} in {result.seconds:.1f} s ({result.frames_per_s:,.0f} frames/s)")


@app.command()
def info(
    dataset: Annotated[str, typer.Argument(help="A local directory or a hub repo id.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Episodes, frames, fps, features and per-task success rate and return of a dataset."""
    from pipelines.info import dataset_info

    result = run_or_fail(lambda: dataset_info(dataset))
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    if not result["complete"]:
        typer.echo(f"{dataset}: collection incomplete, {result['meta_episodes_committed']} of "
                   f"{result['meta_episodes_total']} meta-episodes written "
                   f"({result['meta_episodes_staged']} more finished, waiting to be written).")
        typer.echo(f"resume with: {result['resume']}")
        return
    typer.echo(f"{dataset}: {result['episodes']:,} episodes, {result['frames']:,} frames, "
               f"{result['fps']} fps")
    typer.echo("features: " + ", ".join(
        f"{k} {v['dtype']}{tuple(v['shape'])}" for k, v in result["features"].items()))
    width = max([len(t) for t in result["tasks"]] + [4])
    typer.echo(f"{'task':<{width}}  episodes  success  mean return")
    for task, row in result["tasks"].items():
        success = "-" if row["success_rate"] is None else f"{row['success_rate']:.3f}"
        typer.echo(f"{task:<{width}}  {row['episodes']:>8}  {success:>7}  "
                   f"{row['mean_return']:>11.1f}")


def parse_overrides(items: list[str], option: str = "--model") -> dict:
    """``--model d_model=128 --model n_heads=2``: JSON values, bare strings otherwise."""
    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            fail(f"{option} takes KEY=VALUE, got {item!r}")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    return overrides


@app.command()
def pretrain(
    ctx: typer.Context,
    datasets: Annotated[list[str], typer.Argument(
        help="LeRobot datasets: local directories or hub repo ids (mixed).")],
    out: Annotated[Path | None, typer.Option(help="Run directory.")] = None,
    belief: Annotated[str, typer.Option(help="craft, craft-sd, gru or varibad.")] = "craft",
    steps: Annotated[int, typer.Option(help="Optimiser updates.")] = 2000,
    batch_size: Annotated[int, typer.Option(
        help="Contexts per update (per process under torchrun).")] = 10,
    context_len: Annotated[int | None, typer.Option(
        help="Tokens per training window (default: a whole meta-episode).")] = None,
    relabel: Annotated[bool | None, typer.Option(
        "--relabel/--no-relabel",
        help="Also train on each meta-episode's relabelled rewards (datasets of craft collect "
             "--relabel K): 1 + K contexts from the same states. Default: on under --recipe "
             "goal where every dataset has them.")] = None,
    goal_weight: Annotated[float | None, typer.Option(
        help="Also decode each context's hidden goal (observation.goal, privileged, in every "
             "dataset) from the belief, with this weight (0: unsupervised, the paper). Only "
             "pretraining reads goals. Default: 10 where the relabels are on and every "
             "dataset has the goal, else 0.")] = None,
    dataset_weights: Annotated[str | None, typer.Option(
        help="Share of training windows each DATASET gives, relative, comma-separated in "
             "order (e.g. 1,3: a quarter from the first). Default: every training "
             "meta-episode equally likely.")] = None,
    lr: Annotated[float | None, typer.Option(
        help="Adam learning rate (default: 1e-4 for craft under --recipe goal, else 1e-3, the "
             "paper's).")] = None,
    lr_warmup: Annotated[int, typer.Option(
        help="Updates over which the learning rate rises linearly to --lr (0: constant, as "
             "the paper).")] = 0,
    device: Annotated[str, typer.Option(
        help="auto, cpu or cuda[:N] (under torchrun: cuda, each process its LOCAL_RANK's "
             "GPU).")] = "auto",
    val_fraction: Annotated[float, typer.Option(
        help="Share of task variations held out for validation.")] = 0.1,
    seed: Annotated[int, typer.Option()] = 0,
    resume: Annotated[bool, typer.Option(help="Continue from the last checkpoint.")] = False,
    state_key: StateKey = "observation.state",
    reward_key: RewardKey = "next.reward",
    decode: Annotated[str | None, typer.Option(
        help="next (the paper's ELBO) or all (also past and future rewards, as VariBAD); "
             "default: the model's own (all for varibad, next for the others).")] = None,
    recipe: Annotated[str, typer.Option(
        help="goal (the measured recipe whose latent holds the hidden goal, "
             "docs/belief_recipe.md) or paper (the paper's ELBO).")] = "goal",
    log_every: Annotated[int, typer.Option(help="Steps between metrics lines.")] = 10,
    checkpoint_every: Annotated[int, typer.Option(help="Steps between checkpoints.")] = 500,
    model: Annotated[list[str] | None, typer.Option(
        help="Belief config override KEY=VALUE (repeatable), e.g. d_model=128.")] = None,
    wandb: UseWandb = False,
    config: Annotated[Path | None, typer.Option(help=CONFIG_HELP.format("pretrain"))] = None,
    quiet: Quiet = False,
) -> None:
    """Pretrain a belief model offline on action-free LeRobot data (the ELBO of the paper)."""
    from pipelines.config_file import merge_options
    from pipelines.pretrain import PretrainConfig
    from pipelines.pretrain import pretrain as run_pretrain

    values = dict(
        datasets=datasets, out=out, belief=belief, steps=steps, batch_size=batch_size,
        context_len=context_len, lr=lr, lr_warmup=lr_warmup, device=device,
        val_fraction=val_fraction, seed=seed,
        resume=resume, state_key=state_key, reward_key=reward_key, decode=decode,
        recipe=recipe, log_every=log_every, checkpoint_every=checkpoint_every,
        model=parse_overrides(model or []))
    values["relabel"] = relabel
    values["goal_weight"] = goal_weight
    values["dataset_weights"] = (None if dataset_weights is None else
                                 list(parse_floats(dataset_weights, "--dataset-weights")))
    values["wandb"] = wandb
    given = given_options(ctx, config, values)
    file_config = config
    config = run_or_fail(lambda: merge_options("pretrain", PretrainConfig, given, file_config,
                                               nested=("model",), required=("out",)))
    config.show_progress = not quiet
    run = run_or_fail(lambda: run_pretrain(config))
    from pipelines.distributed import is_main_process

    if is_main_process():  # under torchrun, rank 0 speaks for all
        typer.echo(f"run in {run}: checkpoints/last, metrics.jsonl, eval.json (relabelled "
                   f"views {'on' if config.relabel else 'off'}, goal weight "
                   f"{config.goal_weight:g})")


@app.command()
def probe(
    run: Annotated[str, typer.Argument(
        help="A pretraining run or checkpoint directory, or a hub model id.")],
    dataset: Annotated[str, typer.Argument(help="A local dataset directory or hub repo id.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    state_key: StateKey = "observation.state",
    reward_key: RewardKey = "next.reward",
    positions: Annotated[str, typer.Option(help="Context positions, comma-separated.")] =
        "1,10,100,500,1000",
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Is the belief any good? Linear probes of the latent for task and hidden goal."""
    from pipelines.probe import format_probe, probe_run

    where = tuple(int(p) for p in parse_floats(positions, "--positions"))
    result = run_or_fail(lambda: probe_run(run, dataset, state_key=state_key,
                                           reward_key=reward_key, positions=where, seed=seed))
    typer.echo(json.dumps(result, indent=2) if as_json else format_probe(result))


@app.command()
def finetune(
    ctx: typer.Context,
    out: Annotated[Path | None, typer.Option(help="Run directory.")] = None,
    belief: Annotated[str, typer.Option(
        help="craft, craft-sd, gru, varibad, none (plain PPO on the state), or oracle (the "
        "hidden goal in place of a belief: an upper bound for research, never a result; "
        "labelled so in every report, refused by push and --official).")] = "craft",
    belief_init: Annotated[str | None, typer.Option(
        help="Pretrained belief: a run dir, a checkpoint dir or a hub model id.")] = None,
    belief_mode: Annotated[str, typer.Option(
        help="frozen, finetune (pretrained, then online ELBO) or scratch (the paper's).")] =
        "scratch",
    oracle_noise: Annotated[float, typer.Option(
        help="With --belief oracle: the std (metres) of Gaussian noise on the goal it reads, "
        "drawn once per meta-episode (an oracle that knows the goal only so well).")] = 0.0,
    benchmark: Annotated[str, typer.Option(
        help="ML10, ML45, MT50 or one task such as reach-v3 (ML1); its training tasks.")] =
        "ML10",
    variations: Annotated[int, typer.Option(help="First N variations per task.")] = 50,
    frames: Annotated[int, typer.Option(help="Environment steps in all.")] = 2_000_000,
    num_envs: Annotated[int, typer.Option(help="Environments, one meta-episode each per "
                                               "update.")] = 10,
    episodes_per_meta: Annotated[int, typer.Option(help="n_H: episodes per meta-episode.")] =
        10,
    max_steps: Annotated[int, typer.Option(help="H: steps per episode.")] = 500,
    workers: Annotated[int, typer.Option(help="Environment processes (0: one per core).")] = 0,
    step_groups: StepGroups = 1,
    backend: EnvBackend = "local",
    ray_address: RayAddress = None,
    seed: Annotated[int, typer.Option()] = 0,
    device: Device = "auto",
    belief_kv_dtype: BeliefKvDtype = "auto",
    eval_every: Annotated[int, typer.Option(
        help="Updates between evaluations on train and test tasks (0: none).")] = 0,
    eval_variations: Annotated[int, typer.Option(
        help="Variations of each train and test task per evaluation.")] = 2,
    allow_seen_tasks: AllowSeenTasks = False,
    checkpoint_every: Annotated[int, typer.Option(help="Updates between checkpoints.")] = 5,
    experience: Annotated[bool, typer.Option(
        "--experience/--no-experience", help="Write RUN/experience/ (LeRobot data).")] = True,
    normalize_rewards: Annotated[bool, typer.Option(
        "--normalize-rewards/--no-normalize-rewards",
        help="Divide rewards by the running std of the return.")] = True,
    ppo: Annotated[list[str] | None, typer.Option(
        help="PPO setting KEY=VALUE (repeatable), e.g. update_epochs=4; preset=craft|sdvt "
        "names the settings the paper leaves open (see the README).")] = None,
    elbo: Annotated[list[str] | None, typer.Option(
        help="Online ELBO setting KEY=VALUE (repeatable), e.g. updates=5.")] = None,
    model: Annotated[list[str] | None, typer.Option(
        help="Belief config override KEY=VALUE for a scratch belief (repeatable).")] = None,
    wandb: UseWandb = False,
    config: Annotated[Path | None, typer.Option(help=CONFIG_HELP.format("finetune"))] = None,
    resume: Annotated[bool, typer.Option(help="Continue from the last checkpoint.")] = False,
    quiet: Quiet = False,
) -> None:
    """Meta-train a PPO agent on ML-10 meta-episodes with a belief (frozen, finetuned or
    from scratch); the belief never receives a policy gradient."""
    from pipelines.rl.finetune import config_from
    from pipelines.rl.finetune import finetune as run_finetune

    values = dict(out=out, belief=belief, belief_init=belief_init, belief_mode=belief_mode,
                  oracle_noise=oracle_noise, benchmark=benchmark, variations=variations,
                  frames=frames, num_envs=num_envs,
                  episodes_per_meta=episodes_per_meta, max_steps=max_steps, workers=workers,
                  step_groups=step_groups, backend=backend, ray_address=ray_address,
                  seed=seed, device=device, belief_kv_dtype=belief_kv_dtype,
                  eval_every=eval_every,
                  eval_variations=eval_variations, allow_seen_tasks=allow_seen_tasks,
                  checkpoint_every=checkpoint_every, experience=experience,
                  normalize_rewards=normalize_rewards,
                  ppo=parse_overrides(ppo or [], "--ppo"),
                  elbo=parse_overrides(elbo or [], "--elbo"),
                  model=parse_overrides(model or [], "--model"), resume=resume)
    values["wandb"] = wandb
    given = given_options(ctx, config, values)
    settings = run_or_fail(lambda: config_from(given, config))
    settings.show_progress = not quiet
    try:
        run = run_or_fail(lambda: run_finetune(settings))
    except KeyboardInterrupt:
        typer.echo(f"interrupted; continue with the same command and --resume "
                   f"(from {settings.out}/checkpoints/last)", err=True)
        raise typer.Exit(130) from None
    typer.echo(f"run in {run}: checkpoints/last, metrics.jsonl"
               + (", experience/" if settings.experience else ""))


@app.command()
def plot(
    runs: Annotated[list[Path], typer.Argument(
        help="Run directories (finetune runs; pretraining runs with --dataset).")],
    out: Annotated[Path, typer.Option(help="Directory for the PNG files.")],
    dataset: Annotated[str | None, typer.Option(
        help="Read the beliefs along this LeRobot dataset instead of rolling out the policy."
    )] = None,
    variations: Annotated[int, typer.Option(
        help="Meta-episodes (variations) per task for the belief figures.")] = 2,
    episodes_per_meta: Annotated[int | None, typer.Option(
        help="Rollouts: n_H (default: the run's).")] = None,
    max_steps: Annotated[int | None, typer.Option(
        help="Rollouts: steps per episode (default: the run's).")] = None,
    workers: Annotated[int, typer.Option(help="Rollouts: environment processes.")] = 2,
    seed: Annotated[int, typer.Option(help="Seeds the rollouts and the UMAP layout.")] = 0,
    smooth: Annotated[int, typer.Option(
        help="Learning curves: trailing mean over N logged points (1: raw).")] = 1,
) -> None:
    """The paper's figures as PNG files: learning curves of several runs on shared axes, and
    the belief's pairwise, UMAP and heatmap figures."""
    from pipelines.plots import PlotConfig, make_plots

    config = run_or_fail(lambda: PlotConfig(
        runs=runs, out=out, dataset=dataset, variations=variations,
        episodes_per_meta=episodes_per_meta, max_steps=max_steps, workers=workers, seed=seed,
        smooth=smooth))
    paths = run_or_fail(lambda: make_plots(config))
    typer.echo(f"wrote {len(paths)} figures to {out}:")
    for path in paths:
        typer.echo(f"  {path.name}")


@app.command()
def compare(
    runs: Annotated[list[Path], typer.Argument(
        help="Run directories, report directories or report.json files.")],
    out: Annotated[Path, typer.Option(help="Markdown file to write the table to.")],
    last: Annotated[int, typer.Option(
        help="Without a report: average the last N evaluations (or updates).")] = 5,
) -> None:
    """One markdown table of several runs: mean and std over runs that differ only in seed."""
    from pipelines.compare import compare_runs

    table = run_or_fail(lambda: compare_runs(runs, out, last=last))
    typer.echo(table, nl=False)
    typer.echo(f"(written to {out})")


@app.command()
def evaluate(
    ctx: typer.Context,
    run: Annotated[Path | None, typer.Argument(
        help="A craft finetune run directory (left out with --agent scripted|random).")] = None,
    out: Annotated[Path | None, typer.Option(help="REPORT_DIR, new or empty.")] = None,
    benchmark: Annotated[str | None, typer.Option(
        help="ML10, ML45, MT50, task names joined by ','; default: the run's (else ML10).")] =
        None,
    split: Annotated[str, typer.Option(help="train, test or all.")] = "all",
    variations: Annotated[int, typer.Option(help="First N variations per task.")] = 50,
    episodes_per_meta: Annotated[int | None, typer.Option(
        help="n_H: episodes per meta-episode; default: the run's (else 10).")] = None,
    max_steps: Annotated[int | None, typer.Option(
        help="H: steps per episode; default: the run's (else 500).")] = None,
    benchmark_seed: Annotated[int | None, typer.Option(
        help="Seed of the benchmark's variations; default: the run's (else 0).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the resets and of the random agent.")] = 0,
    agent: Annotated[str, typer.Option(
        help="policy (RUN's), scripted (sees the hidden goal) or random.")] = "policy",
    official: Annotated[bool, typer.Option(
        help="Also run metaworld.evaluation.metalearning_evaluation on the test split.")] =
        False,
    official_scale: Annotated[list[str] | None, typer.Option(
        help="metalearning_evaluation setting KEY=VALUE (repeatable), e.g. num_evals=2.")] =
        None,
    allow_seen_tasks: AllowSeenTasks = False,
    num_envs: Annotated[int, typer.Option(help="Meta-episodes played at once.")] = 30,
    workers: Annotated[int, typer.Option(help="Environment processes (0: one per core).")] = 0,
    step_groups: StepGroups = 1,
    backend: EnvBackend = "local",
    ray_address: RayAddress = None,
    device: Device = "auto",
    belief_kv_dtype: BeliefKvDtype = "auto",
    wandb: UseWandb = False,
    config: Annotated[Path | None, typer.Option(help=CONFIG_HELP.format("evaluate"))] = None,
    quiet: Quiet = False,
) -> None:
    """Score a run (or a reference agent) per task and split: the paper's return and success
    tables, in REPORT_DIR/report.json and report.md."""
    from pipelines.config_file import merge_options
    from pipelines.rl.evaluate import EvaluateConfig
    from pipelines.rl.evaluate import evaluate as run_evaluate

    if out is None:
        fail("evaluate needs --out REPORT_DIR")
    values = dict(
        out=out, run=run, agent=agent, benchmark=benchmark, split=split,
        variations=variations, episodes_per_meta=episodes_per_meta, max_steps=max_steps,
        benchmark_seed=benchmark_seed, seed=seed, num_envs=num_envs, workers=workers,
        step_groups=step_groups, backend=backend, ray_address=ray_address, device=device,
        belief_kv_dtype=belief_kv_dtype, official=official, allow_seen_tasks=allow_seen_tasks,
        official_scale=parse_overrides(official_scale or [], "--official-scale"))
    values["wandb"] = wandb
    given = given_options(ctx, config, values)
    file_config = config
    config = run_or_fail(lambda: merge_options("evaluate", EvaluateConfig, given, file_config,
                                               nested=("official_scale",)))
    config.show_progress = not quiet
    report = run_or_fail(lambda: run_evaluate(config))
    for split_name in ("train", "test", "total"):
        if split_name in report:
            row = report[split_name]
            typer.echo(f"{split_name:<5}  success {row['success']:.3f}  "
                       f"return {row['return']:.1f}  ({row['tasks']} tasks)")
    if "official" in report:
        typer.echo(f"official  success {report['official']['success']:.3f}  "
                   f"return {report['official']['return']:.1f}")
    typer.echo(f"report in {out}: report.md, report.json, meta_episodes.jsonl")


@app.command()
def push(
    path: Annotated[Path, typer.Argument(
        help="A LeRobot dataset root, or a belief run or checkpoint directory.")],
    repo_id: Annotated[str, typer.Option(help="The hub repo to create or update: owner/name.")],
    private: Annotated[bool, typer.Option(help="Create the repo private.")] = False,
) -> None:
    """Share a dataset or a belief model on the Hugging Face hub (token: `hf auth login`)."""
    from pipelines.push import PushConfig
    from pipelines.push import push as run_push

    config = run_or_fail(lambda: PushConfig(path=path, repo_id=repo_id, private=private))
    result = run_or_fail(lambda: run_push(config))
    sent = f" ({', '.join(result.files)})" if result.files else ""
    typer.echo(f"pushed {result.kind} {path} to {result.url}{sent}")


@app.command("import-mcap")
def import_mcap(
    paths: Annotated[list[Path], typer.Argument(
        metavar="FILE... OUT", help="MCAP recordings, then the output directory (a new LeRobot "
        "dataset).")],
    state_topic: Annotated[str, typer.Option(help="Topic of the state messages (one a frame).")],
    state_field: Annotated[str, typer.Option(
        help="Dotted path(s) to the state in a message, joined by ',' and concatenated, e.g. "
        "pose.position,joints (an object or array: its numbers in order).")],
    reward_topic: Annotated[str, typer.Option(help="Topic of the reward messages.")],
    reward_field: Annotated[str, typer.Option(help="Dotted path to the reward (one number).")],
    success_topic: Annotated[str | None, typer.Option(help="Topic of success messages.")] = None,
    success_field: Annotated[str | None, typer.Option(
        help="Dotted path to success (true/false or a number, nonzero: success).")] = None,
    episode_topic: Annotated[str | None, typer.Option(
        help="Each message on this topic starts an episode.")] = None,
    episode_gap_s: Annotated[float | None, typer.Option(
        help="Without --episode-topic: a pause of more than this many seconds between states "
        "starts an episode (default 1.0).")] = None,
    task_field: Annotated[str | None, typer.Option(
        help="Dotted path to the task name in the --episode-topic's messages.")] = None,
    task: Annotated[str, typer.Option(help="Task name of the episodes.")] = "recording",
    fps: Annotated[int, typer.Option(
        help="Frame rate of the states: the dataset's fps; rewards align within half a frame."
    )] = 80,
) -> None:
    """Import MCAP recordings (JSON messages) as an action-free LeRobot dataset for pretrain."""
    from pipelines.mcap_import import ImportConfig
    from pipelines.mcap_import import import_mcap as run_import

    if len(paths) < 2:
        fail("import-mcap needs at least one FILE and then OUT")
    config = run_or_fail(lambda: ImportConfig(
        files=paths[:-1], out=paths[-1], state_topic=state_topic, state_field=state_field,
        reward_topic=reward_topic, reward_field=reward_field, success_topic=success_topic,
        success_field=success_field, episode_topic=episode_topic, episode_gap_s=episode_gap_s,
        task_field=task_field, task=task, fps=fps))
    result = run_or_fail(lambda: run_import(config))
    typer.echo(f"read {result.files} file(s): " + ", ".join(
        f"{topic} {count:,} messages" for topic, count in result.messages.items()))
    typer.echo(f"wrote {result.episodes:,} episodes, {result.frames:,} frames of a "
               f"{result.state_dim}-d state to {result.out} in {result.seconds:.1f} s")
    dropped = f"states dropped: {result.dropped_no_reward:,} without a reward in reach"
    if config.success_topic is not None:
        dropped += f", {result.dropped_no_success:,} without a success"
    if result.short_episodes:
        dropped += f"; one-frame episodes left out: {result.short_episodes:,}"
    typer.echo(dropped)
    rate = result.state_rate_hz
    if rate is not None and abs(rate - fps) > 0.1 * fps:
        typer.echo(f"note: the states arrive at about {rate:.3g} Hz, not the --fps {fps} the "
                   "dataset records; pass --fps to match")


@app.command("export-mcap")
def export_mcap(
    dataset: Annotated[str, typer.Argument(help="A local dataset directory or hub repo id.")],
    out: Annotated[Path, typer.Argument(help="The MCAP file to write (new).")],
    episodes: Annotated[str | None, typer.Option(
        help="Episode indices joined by ',', ranges allowed: 0,3 or 2-5 (default: all).")] =
        None,
    belief: Annotated[str | None, typer.Option(
        help="Also write the belief's mean and std at each frame: a pretraining run, a "
        "checkpoint dir or a hub model id.")] = None,
    state_key: StateKey = "observation.state",
    reward_key: RewardKey = "next.reward",
    device: Annotated[str, typer.Option(help="Where the belief runs: cpu or cuda[:N].")] = "cpu",
) -> None:
    """Export a dataset's episodes (and a belief along them) as MCAP, to scrub in Foxglove."""
    from pipelines.mcap_export import ExportConfig, parse_episodes
    from pipelines.mcap_export import export_mcap as run_export

    config = run_or_fail(lambda: ExportConfig(
        dataset=dataset, out=out,
        episodes=None if episodes is None else parse_episodes(episodes), belief=belief,
        state_key=state_key, reward_key=reward_key, device=device))
    result = run_or_fail(lambda: run_export(config))
    typer.echo(f"wrote {result.episodes:,} episodes, {result.frames:,} frames to {out}: " +
               ", ".join(f"{topic} {count:,}" for topic, count in result.messages.items()))
    typer.echo(f"import back with: craft import-mcap {out} NEW_DATASET {result.import_flags}")


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
