"""Build belief models by name, and save / load them as JSON + safetensors (never pickle).

A checkpoint is a directory with
  config.json        {"format": "craft-belief", "version": 1, "model_type": ..., "config": {...},
                      "trained_on": {"tasks": {name: [split, ...]}, ...} where known}
  model.safetensors  weights and the normalisation buffers

``load_belief`` takes a local path or a hub model id (``owner/name``, see ``resolve_model``).
What it trusts, since a hub model is anybody's upload:
  - it opens exactly two files, config.json (parsed as JSON) and model.safetensors (read with
    safetensors, which holds raw tensors and cannot run code); it never unpickles anything, and
    any other file of the directory or snapshot (a planted ``*.pt``, ``*.bin``, ``*.pkl``) is
    never opened;
  - a config.json with keys or config fields the model type does not know, or a
    model.safetensors whose tensor names or shapes differ from the model its config builds, is
    refused with a ValueError that names the key or tensor;
  - the model card (README.md) and eval.json are for people: nothing is built from them, so
    their content, whatever it is, cannot change what is loaded.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from craft_model.configuration_belief import BeliefConfig
from craft_model.configuration_craft import CraftConfig
from craft_model.configuration_gru import GRUConfig
from craft_model.configuration_varibad import VariBADConfig
from craft_model.modeling_belief import BeliefModel, StatLike
from craft_model.modeling_craft import CraftBelief
from craft_model.modeling_gru import GRUBelief
from craft_model.modeling_varibad import VariBADBelief

FORMAT = "craft-belief"
FORMAT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"

# CLI name -> (config class, model class, fields the name fixes)
MODEL_TYPES: dict[str, tuple[type[BeliefConfig], type[BeliefModel], dict]] = {
    "craft": (CraftConfig, CraftBelief, {"decode_state": False}),
    "craft-sd": (CraftConfig, CraftBelief, {"decode_state": True}),
    "gru": (GRUConfig, GRUBelief, {}),
    "varibad": (VariBADConfig, VariBADBelief, {}),
}


def needs_actions(model_type: str, fields: dict) -> bool:
    """Whether ``build_belief(model_type, **fields)`` gives a model that ``needs_actions``,
    told before it is built (a pipeline loads its data, and the statistics it is built with,
    first)."""
    if model_type not in MODEL_TYPES:
        raise ValueError(f"unknown belief model type {model_type!r}; known: {list(MODEL_TYPES)}")
    config_class, model_class, fixed = MODEL_TYPES[model_type]
    defaults = {f.name: f.default for f in dataclasses.fields(config_class)}
    decode_state = {**defaults, **fields, **fixed}["decode_state"]
    return model_class.uses_actions or bool(decode_state)


def _model_class(config: BeliefConfig) -> type[BeliefModel]:
    for config_class, model_class, _ in MODEL_TYPES.values():
        if type(config) is config_class:
            return model_class
    raise ValueError(f"no belief model for config type {type(config).__name__}")


def _make_config(model_type: str, fields: dict) -> BeliefConfig:
    if model_type not in MODEL_TYPES:
        raise ValueError(f"unknown belief model type {model_type!r}; known: {list(MODEL_TYPES)}")
    config_class, _, fixed = MODEL_TYPES[model_type]
    names = {f.name for f in dataclasses.fields(config_class)}
    unexpected = sorted(set(fields) - names)
    if unexpected:
        raise ValueError(
            f"unexpected {model_type} config fields {unexpected}; known: {sorted(names)}"
        )
    for key, value in fixed.items():
        if key in fields and fields[key] != value:
            raise ValueError(f"model type {model_type!r} requires {key}={value}, got "
                             f"{fields[key]!r}")
    try:
        return config_class(**{**fields, **fixed})
    except TypeError as err:  # a required field (state_dim) is missing
        raise ValueError(f"invalid {model_type} config: {err}") from err


def build_belief(model: str | BeliefConfig, state_dim: int | None = None,
                 action_dim: int | None = None, *, state_mean: StatLike | None = None,
                 state_std: StatLike | None = None, reward_mean: StatLike | None = None,
                 reward_std: StatLike | None = None, goal_mean: StatLike | None = None,
                 goal_std: StatLike | None = None, **overrides) -> BeliefModel:
    """A fresh belief model by CLI name ("craft", "craft-sd", "gru", "varibad") or config.

    `overrides` are config fields; normalisation statistics (raw data scale, see
    `BeliefModel.set_normalization`) are stored as buffers and saved with the weights.
    """
    fields = dict(overrides)
    if state_dim is not None:
        fields["state_dim"] = state_dim
    if action_dim is not None:
        fields["action_dim"] = action_dim
    if isinstance(model, BeliefConfig):
        names = {f.name for f in dataclasses.fields(model)}
        unexpected = sorted(set(fields) - names)
        if unexpected:
            raise ValueError(f"unexpected config fields {unexpected}; known: {sorted(names)}")
        config = dataclasses.replace(model, **fields)
    else:
        config = _make_config(model, fields)
    belief = _model_class(config)(config)
    belief.set_normalization(state_mean, state_std, reward_mean, reward_std, goal_mean, goal_std)
    return belief


def save_belief(belief: BeliefModel, directory: str | os.PathLike) -> Path:
    """Write `directory`/config.json and `directory`/model.safetensors; returns the directory.

    Files are written under temporary names and renamed, so a crash never leaves a
    half-written checkpoint under the final names.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "model_type": belief.model_type,
            "config": dataclasses.asdict(belief.config)}
    if belief.trained_on is not None:
        meta["trained_on"] = belief.trained_on
    tensors = {k: v.detach().cpu().contiguous() for k, v in belief.state_dict().items()}
    tmp_weights = directory / (WEIGHTS_NAME + ".tmp")
    save_file(tensors, str(tmp_weights), metadata={"format": FORMAT,
                                                   "model_type": belief.model_type})
    tmp_config = directory / (CONFIG_NAME + ".tmp")
    tmp_config.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp_weights, directory / WEIGHTS_NAME)
    os.replace(tmp_config, directory / CONFIG_NAME)
    return directory


# What a belief checkpoint on a hub consists of; nothing else is fetched (never a pickle).
MODEL_FILES = [CONFIG_NAME, WEIGHTS_NAME, "README.md", "eval.json"]
HUB_MODEL_ID = re.compile(r"^[\w.-]+/[\w.-]+$")


def resolve_model(name: str | os.PathLike) -> Path:
    """A belief checkpoint: a local path as is, or a hub model id's cached snapshot.

    Online the snapshot is downloaded (or refreshed) into huggingface_hub's cache; with
    ``HF_HUB_OFFLINE=1`` a cached copy is returned without a network call. Only the files of
    MODEL_FILES are fetched (JSON, safetensors and the model card).
    """
    path = Path(name).expanduser()
    if path.exists():
        return path
    name = str(name)
    if not HUB_MODEL_ID.match(name):
        raise ValueError(f"{name} is neither a path nor a hub model id (owner/name)")
    from huggingface_hub import snapshot_download  # only when a hub id is given

    try:
        # the cache directory read at each call (huggingface_hub reads it once, at import)
        return Path(snapshot_download(name, repo_type="model", allow_patterns=MODEL_FILES,
                                      cache_dir=os.getenv("HF_HUB_CACHE")))
    except Exception as e:  # noqa: BLE001 - the hub's many error types, reported in one line
        raise ValueError(f"cannot open belief model {name}: not a local path, and the hub gave "
                         f"{e.__class__.__name__}: {str(e).splitlines()[0] if str(e) else ''} "
                         "(offline? the model must be in the huggingface_hub cache)") from None


def checkpoint_dir(path: str | os.PathLike) -> Path:
    """The directory holding config.json and model.safetensors that ``path`` names.

    path: a checkpoint directory, one of its files, a run directory (its checkpoints/last), or
    a hub model id (its snapshot, which must hold the checkpoint at the top).
    """
    local = Path(path).expanduser()
    if not local.exists():
        if not HUB_MODEL_ID.match(str(path)):
            raise ValueError(f"no belief checkpoint at {local}: no such path (nor a hub model "
                             "id, owner/name)")
        snapshot = resolve_model(path)
        if not (snapshot / CONFIG_NAME).is_file():
            raise ValueError(f"hub model {path} holds no {CONFIG_NAME}: not a belief checkpoint")
        return snapshot
    if local.is_file():
        local = local.parent
    # a run directory has its own config.json beside checkpoints/: the checkpoint wins
    for candidate in (local / "checkpoints" / "last", local):
        if (candidate / CONFIG_NAME).is_file():
            return candidate
    raise ValueError(
        f"no belief checkpoint at {local}: expected {CONFIG_NAME} there or in checkpoints/last/"
    )


def load_belief(path: str | os.PathLike, expected_type: str | None = None,
                device: str | torch.device = "cpu") -> BeliefModel:
    """Rebuild a saved belief model, in eval mode.

    path: a checkpoint directory, one of its files, a run directory containing
    checkpoints/last/, or a hub model id. expected_type: raise unless the checkpoint is of this
    model type. Reads config.json and model.safetensors only (see the module docstring).
    """
    directory = checkpoint_dir(path)
    try:
        meta = json.loads((directory / CONFIG_NAME).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{directory / CONFIG_NAME} is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{directory / CONFIG_NAME} is not a {FORMAT} checkpoint config")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{directory}: checkpoint format version {meta.get('version')!r}, "
                         f"this code reads version {FORMAT_VERSION}")
    unexpected = sorted(set(meta) - {"format", "version", "model_type", "config", "trained_on"})
    if unexpected:
        raise ValueError(f"{directory / CONFIG_NAME}: unexpected keys {unexpected}")
    model_type = meta.get("model_type")
    if expected_type is not None and model_type != expected_type:
        raise ValueError(
            f"{directory} holds a {model_type!r} belief model, expected {expected_type!r}"
        )
    if not isinstance(meta.get("config"), dict):
        raise ValueError(f"{directory / CONFIG_NAME}: 'config' must be an object")
    config = _make_config(model_type, meta["config"])
    belief = _model_class(config)(config)
    weights_path = directory / WEIGHTS_NAME
    if not weights_path.is_file():
        raise ValueError(f"{directory}: missing {WEIGHTS_NAME}")
    try:
        tensors = load_file(str(weights_path))
    except SafetensorError as err:
        raise ValueError(f"{weights_path} is not a readable safetensors file: {err}") from err
    expected = belief.state_dict()
    problems = [f"missing {k}" for k in sorted(set(expected) - set(tensors))]
    problems += [f"unexpected {k}" for k in sorted(set(tensors) - set(expected))]
    problems += [f"{k}: checkpoint {tuple(tensors[k].shape)} vs model "
                 f"{tuple(expected[k].shape)}" for k in sorted(set(expected) & set(tensors))
                 if tensors[k].shape != expected[k].shape]
    if problems:
        shown = "; ".join(problems[:10]) + (" ..." if len(problems) > 10 else "")
        raise ValueError(f"{weights_path} does not match its {model_type} config: {shown}")
    belief.load_state_dict(tensors)
    belief.trained_on = _trained_on(meta.get("trained_on"), directory / CONFIG_NAME)
    return belief.to(device).eval()


def _trained_on(record: object, path: Path) -> dict | None:
    """The checkpoint's record of the tasks it was trained on, checked for shape only."""
    if record is None:
        return None
    tasks = record.get("tasks") if isinstance(record, dict) else None
    if not isinstance(tasks, dict) or not all(
            isinstance(k, str) and isinstance(v, list) and all(isinstance(s, str) for s in v)
            for k, v in tasks.items()):
        raise ValueError(f"{path}: 'trained_on' must be an object with 'tasks': "
                         "{task: [split, ...]}")
    return record
