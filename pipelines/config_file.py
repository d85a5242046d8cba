"""``--config FILE``: a command's options from one table of a TOML file, flags overriding it.

One file can hold a whole experiment, one table per command (``configs/paper_ml10.toml``):

    [collect]            # craft collect OUT --config FILE
    [pretrain]           # craft pretrain DATASET... --config FILE
    [finetune]           # craft finetune --config FILE
    [finetune.ppo]       # nested tables merge key by key with --ppo KEY=VALUE
    [evaluate]           # craft evaluate RUN --config FILE

A file with none of these tables is read as one command's options at its top level.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path

COMMANDS = ("collect", "pretrain", "finetune", "evaluate")


def load_section(path: str | os.PathLike, command: str, config_type: type) -> dict:
    """The options for ``command`` in the TOML file at ``path``; unknown keys are refused."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"--config {path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"--config {path} is not valid TOML: {e}") from None
    if any(name in data for name in COMMANDS):
        data = data.get(command, {})
    names = {f.name for f in dataclasses.fields(config_type)} - {"show_progress"}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"--config {path} [{command}]: unknown options {unknown}; "
                         f"known: {sorted(names)}")
    return data


def merge_options(command: str, config_type: type, options: Mapping,
                  file: str | os.PathLike | None = None, nested: tuple[str, ...] = (),
                  required: tuple[str, ...] = ()):
    """``config_type`` built from defaults < the file's ``[command]`` table < ``options``.

    ``options`` are the flags given (None: not given). Tables named in ``nested`` (a
    finetune's ``ppo``, ``elbo``, ``model``) merge key by key rather than replace. A field of
    ``required`` missing from both is refused by its flag's name.
    """
    merged: dict = load_section(file, command, config_type) if file else {}
    for key, value in options.items():
        if value is None:
            continue
        if key in nested and isinstance(value, Mapping):
            merged[key] = {**merged.get(key, {}), **value}
        else:
            merged[key] = value
    for key in required:
        if merged.get(key) is None:
            flag = "--" + key.replace("_", "-")
            raise ValueError(f"{command} needs {flag} (or {key} = ... in the --config file)")
    try:
        return config_type(**merged)
    except TypeError as e:  # a required option missing, or an unknown key in a nested table
        raise ValueError(f"invalid {command} options: {e}") from None


def check_at_least(config: object, names: tuple[str, ...], minimum: int = 1,
                   flags: Mapping[str, str] | None = None) -> None:
    """Refuse a field of ``config`` in ``names`` below ``minimum`` (None, "not set", passes),
    naming its flag: ``--field-name``, or ``flags[name]`` where the flag is called otherwise."""
    for name in names:
        value = getattr(config, name)
        if value is not None and value < minimum:
            flag = (flags or {}).get(name, f"--{name.replace('_', '-')}")
            raise ValueError(f"{flag} must be at least {minimum}, got {value}")
