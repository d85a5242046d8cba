"""Every ``craft`` option's default is the default of the config field it sets.

The commands keep their defaults as literals (so that ``craft --help`` need not import the
pipelines); this test is what keeps each literal equal to its dataclass's, or to the keyword
default of the pipeline function a command calls. An option that sets no field must be named
in ``CLI_ONLY``, so a new option is either checked here or declared outside any config.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field

import click
import pytest
import typer.main

from cli.main import app, parse_floats
from pipelines.collect import CollectConfig
from pipelines.compare import compare_runs
from pipelines.info import dataset_info
from pipelines.mcap_export import ExportConfig
from pipelines.mcap_import import ImportConfig
from pipelines.plots import PlotConfig
from pipelines.pretrain import PretrainConfig
from pipelines.probe import probe_run
from pipelines.push import PushConfig
from pipelines.rl.evaluate import EvaluateConfig
from pipelines.rl.finetune import FinetuneConfig

NO_DEFAULT = object()


@dataclass
class Target:
    """What a command builds from its options: a config dataclass or a pipeline function."""

    config: type | Callable
    # CLI parameter name -> field name, where the two differ
    renames: dict[str, str] = field(default_factory=dict)
    # CLI parameter name -> how the command turns the option's text into the field's value
    parse: dict[str, Callable] = field(default_factory=dict)
    # options that set no field: the command's own switches, and KEY=VALUE lists laid over a
    # nested config's defaults (their default, none given, restates nothing)
    cli_only: frozenset[str] = frozenset()


def parse_ints(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in parse_floats(text, "--positions"))


RUN_SWITCHES = frozenset({"config", "quiet"})  # a TOML file to read; no progress bar
TARGETS: dict[str, Target] = {
    "collect": Target(CollectConfig,
                      renames={"actions": "record_actions", "commit_every": "commit_every_frames"},
                      parse={"noise": lambda text: parse_floats(text, "--noise")},
                      cli_only=RUN_SWITCHES),
    "info": Target(dataset_info, cli_only=frozenset({"as_json"})),
    "pretrain": Target(PretrainConfig, cli_only=RUN_SWITCHES | {"model"}),
    "probe": Target(probe_run, parse={"positions": parse_ints},
                    cli_only=frozenset({"as_json"})),
    "finetune": Target(FinetuneConfig, cli_only=RUN_SWITCHES | {"ppo", "elbo", "model"}),
    "plot": Target(PlotConfig),
    "compare": Target(compare_runs),
    "evaluate": Target(EvaluateConfig, cli_only=RUN_SWITCHES | {"official_scale"}),
    "push": Target(PushConfig),
    "import-mcap": Target(ImportConfig, renames={"paths": "files"}),
    "export-mcap": Target(ExportConfig),
}


def field_defaults(config: type | Callable) -> dict[str, object]:
    """Each field's (or keyword's) default; NO_DEFAULT where the caller must give it."""
    if dataclasses.is_dataclass(config):
        defaults = {}
        for f in dataclasses.fields(config):
            if f.default is not dataclasses.MISSING:
                defaults[f.name] = f.default
            elif f.default_factory is not dataclasses.MISSING:
                defaults[f.name] = f.default_factory()
            else:
                defaults[f.name] = NO_DEFAULT
        return defaults
    return {name: NO_DEFAULT if p.default is inspect.Parameter.empty else p.default
            for name, p in inspect.signature(config).parameters.items()}


def commands() -> dict[str, click.Command]:
    group = typer.main.get_command(app)
    assert isinstance(group, click.Group)
    return dict(group.commands)


def checked_options(name: str, command: click.Command) -> list[tuple[str, object, object]]:
    """(option, CLI default, field default) of each option of ``name`` that has a default."""
    target = TARGETS[name]
    defaults = field_defaults(target.config)
    params = {p.name: p for p in command.params}
    stale = sorted(target.cli_only - set(params))
    assert not stale, f"{name}: CLI_ONLY names options the command lacks: {stale}"
    rows = []
    for param in command.params:
        if param.name in target.cli_only:
            continue
        key = target.renames.get(param.name, param.name)
        assert key in defaults, (
            f"craft {name} {param.opts[0]} sets no field of {target.config.__name__}: map it "
            f"(renames) or name it in cli_only")
        if param.required or defaults[key] is NO_DEFAULT:
            continue  # the user gives it, or the command refuses its absence itself
        cli_default = param.default
        if cli_default is not None and param.name in target.parse:
            cli_default = target.parse[param.name](cli_default)
        rows.append((f"{name} {param.opts[0]}", cli_default, defaults[key]))
    return rows


def test_every_command_is_covered():
    assert set(commands()) == set(TARGETS)


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_cli_defaults_equal_the_config_defaults(name):
    command = commands()[name]
    rows = checked_options(name, command)
    helps = {f"{name} {p.opts[0]}": getattr(p, "help", None) or "" for p in command.params}
    wrong = []
    for option, cli_default, default in rows:
        if cli_default is None and default is not None:
            # "not given" left to the config: the help must still say what that means
            if str(default) not in helps[option]:
                wrong.append(f"{option}: None, and its help does not show {default!r}")
        elif cli_default != default or type(cli_default) is not type(default):
            wrong.append(f"{option}: CLI {cli_default!r}, {TARGETS[name].config.__name__} "
                         f"{default!r}")
    assert not wrong, "\n".join(wrong)
    if name != "info":  # info's one option is a switch of the CLI's own
        assert rows, f"{name}: no option checked"
