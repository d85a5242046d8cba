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


@app.command()
def collect(
    out: Annotated[Path, typer.Argument(help="Output directory (a new LeRobot dataset).")],
    benchmark: Annotated[str, typer.Option(
        help="ML10, ML45, MT50, a task name such as reach-v3 (ML1), or task names joined by ','."
    )] = "ML10",
    split: Annotated[str, typer.Option(help="train, test or all.")] = "all",
    variations: Annotated[int, typer.Option(help="First N of the 50 variations per task.")] = 50,
    meta_episodes: Annotated[int, typer.Option(help="Meta-episodes per variation.")] = 1,
    episodes_per_meta: Annotated[int, typer.Option(
        help="n_H: consecutive episodes on one variation.")] = 10,
    max_steps: Annotated[int, typer.Option(help="Steps per episode.")] = 500,
    noise: Annotated[str, typer.Option(
        help="Action-noise std, comma-separated; meta-episodes cycle through the list.")] = "0.0",
    policy: Annotated[str, typer.Option(help="scripted (sees the true goal) or random.")] =
        "scripted",
    actions: Annotated[bool, typer.Option("--actions/--no-actions",
                                          help="Record the action column.")] = True,
    workers: Annotated[int, typer.Option(help="Simulation processes.")] = 2,
    seed: Annotated[int, typer.Option(help="Seed of the variations, noise and resets.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted collection.")] = False,
    commit_every: Annotated[int, typer.Option(
        help="Frames between durable commits (what a kill costs in re-writing).")] = 100_000,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Run MetaWorld's scripted policies and store action-free meta-episodes as LeRobot data."""
    from pipelines.collect import CollectConfig
    from pipelines.collect import collect as run_collect

    config = run_or_fail(lambda: CollectConfig(
        out=out, benchmark=benchmark, split=split, variations=variations,
        meta_episodes=meta_episodes, episodes_per_meta=episodes_per_meta, max_steps=max_steps,
        noise=parse_floats(noise, "--noise"), policy=policy, record_actions=actions,
        workers=workers, seed=seed, resume=resume, commit_every_frames=commit_every,
    ))
    try:
        result = run_or_fail(lambda: run_collect(config, show_progress=not quiet))
    except KeyboardInterrupt:
        typer.echo(f"interrupted; resume with: craft collect {out} {config.flags()} --resume",
                   err=True)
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
    datasets: Annotated[list[str], typer.Argument(
        help="LeRobot datasets: local directories or hub repo ids (mixed).")],
    out: Annotated[Path, typer.Option(help="Run directory.")],
    belief: Annotated[str, typer.Option(help="craft, craft-sd, gru or varibad.")] = "craft",
    steps: Annotated[int, typer.Option(help="Optimiser updates.")] = 2000,
    batch_size: Annotated[int, typer.Option(help="Contexts per update.")] = 10,
    context_len: Annotated[int | None, typer.Option(
        help="Tokens per training window (default: a whole meta-episode).")] = None,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 1e-3,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda[:N].")] = "auto",
    val_fraction: Annotated[float, typer.Option(
        help="Share of task variations held out for validation.")] = 0.1,
    seed: Annotated[int, typer.Option()] = 0,
    resume: Annotated[bool, typer.Option(help="Continue from the last checkpoint.")] = False,
    state_key: Annotated[str, typer.Option(help="Column holding the state.")] =
        "observation.state",
    reward_key: Annotated[str, typer.Option(help="Column holding the reward.")] = "next.reward",
    decode: Annotated[str, typer.Option(
        help="next (the paper's ELBO) or all (also past and future rewards, as VariBAD).")] =
        "next",
    log_every: Annotated[int, typer.Option(help="Steps between metrics lines.")] = 10,
    checkpoint_every: Annotated[int, typer.Option(help="Steps between checkpoints.")] = 500,
    model: Annotated[list[str] | None, typer.Option(
        help="Belief config override KEY=VALUE (repeatable), e.g. d_model=128.")] = None,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Pretrain a belief model offline on action-free LeRobot data (the ELBO of the paper)."""
    from pipelines.pretrain import PretrainConfig
    from pipelines.pretrain import pretrain as run_pretrain

    config = run_or_fail(lambda: PretrainConfig(
        datasets=datasets, out=out, belief=belief, steps=steps, batch_size=batch_size,
        context_len=context_len, lr=lr, device=device, val_fraction=val_fraction, seed=seed,
        resume=resume, state_key=state_key, reward_key=reward_key, decode=decode,
        log_every=log_every, checkpoint_every=checkpoint_every,
        model=parse_overrides(model or []), show_progress=not quiet))
    run = run_or_fail(lambda: run_pretrain(config))
    typer.echo(f"run in {run}: checkpoints/last, metrics.jsonl, eval.json")


@app.command()
def probe(
    run: Annotated[str, typer.Argument(help="A pretraining run or checkpoint directory.")],
    dataset: Annotated[str, typer.Argument(help="A local dataset directory or hub repo id.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    state_key: Annotated[str, typer.Option(help="Column holding the state.")] =
        "observation.state",
    reward_key: Annotated[str, typer.Option(help="Column holding the reward.")] = "next.reward",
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
        help="craft, craft-sd, gru, varibad, or none (plain PPO on the state).")] = "craft",
    belief_init: Annotated[str | None, typer.Option(
        help="Pretrained belief: a run dir, a checkpoint dir or a hub model id.")] = None,
    belief_mode: Annotated[str, typer.Option(
        help="frozen, finetune (pretrained, then online ELBO) or scratch (the paper's).")] =
        "scratch",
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
    seed: Annotated[int, typer.Option()] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda[:N].")] = "auto",
    eval_every: Annotated[int, typer.Option(
        help="Updates between evaluations on train and test tasks (0: none).")] = 0,
    checkpoint_every: Annotated[int, typer.Option(help="Updates between checkpoints.")] = 5,
    experience: Annotated[bool, typer.Option(
        "--experience/--no-experience", help="Write RUN/experience/ (LeRobot data).")] = True,
    normalize_rewards: Annotated[bool, typer.Option(
        "--normalize-rewards/--no-normalize-rewards",
        help="Divide rewards by the running std of the return.")] = True,
    ppo: Annotated[list[str] | None, typer.Option(
        help="PPO setting KEY=VALUE (repeatable), e.g. update_epochs=4.")] = None,
    elbo: Annotated[list[str] | None, typer.Option(
        help="Online ELBO setting KEY=VALUE (repeatable), e.g. updates=5.")] = None,
    model: Annotated[list[str] | None, typer.Option(
        help="Belief config override KEY=VALUE for a scratch belief (repeatable).")] = None,
    config: Annotated[Path | None, typer.Option(
        help="TOML file of these options ([finetune] table); flags given override it.")] =
        None,
    resume: Annotated[bool, typer.Option(help="Continue from the last checkpoint.")] = False,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
) -> None:
    """Meta-train a PPO agent on ML-10 meta-episodes with a belief (frozen, finetuned or
    from scratch); the belief never receives a policy gradient."""
    from click.core import ParameterSource

    from pipelines.finetune import config_from
    from pipelines.finetune import finetune as run_finetune

    values = dict(out=out, belief=belief, belief_init=belief_init, belief_mode=belief_mode,
                  benchmark=benchmark, variations=variations, frames=frames, num_envs=num_envs,
                  episodes_per_meta=episodes_per_meta, max_steps=max_steps, workers=workers,
                  seed=seed, device=device, eval_every=eval_every,
                  checkpoint_every=checkpoint_every, experience=experience,
                  normalize_rewards=normalize_rewards,
                  ppo=parse_overrides(ppo or [], "--ppo"),
                  elbo=parse_overrides(elbo or [], "--elbo"),
                  model=parse_overrides(model or [], "--model"), resume=resume)
    # with --config, a flag counts only where it was given; otherwise every default applies
    given = {k: v for k, v in values.items()
             if config is None or ctx.get_parameter_source(k) in (
                 ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)}
    settings = run_or_fail(lambda: config_from(given, config))
    settings.show_progress = not quiet
    run = run_or_fail(lambda: run_finetune(settings))
    typer.echo(f"run in {run}: checkpoints/last, metrics.jsonl, experience/")


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
