"""``craft push PATH --repo-id ID``: share a LeRobot dataset or a belief model on the hub.

A dataset goes up through lerobot's own ``LeRobotDataset.push_to_hub``: its files (less
``images/``), lerobot's dataset card, and a tag of the codebase version, so ``craft pretrain ID``
and lerobot both read it back.

A belief model is sent in two steps, so that everything but the network call can be checked
here: :func:`build_model_folder` assembles, in a new temporary folder, exactly what goes up
(config.json, model.safetensors, eval.json when it describes this checkpoint, and a model card
README.md), then :func:`upload_model_folder` sends that folder in one ``upload_folder`` call.
Nothing else of a run is sent: never trainer_state.pt, optimiser state, a policy, or anything
pickled; only ``*.json``, ``*.safetensors`` and README.md are even allowed to go up.

Tokens come from the usual huggingface_hub login (``hf auth login``, or HF_TOKEN), which
``HfApi`` reads itself: this module never reads a token's value, prints it, or writes it into a
run directory or a card.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from craft_data.collection_store import collection_status
from craft_data.frames import read_info
from craft_data.hub import REPO_ID, is_dataset_root, resolve_dataset
from craft_data.lerobot_io import open_dataset, silence_lerobot_logging
from craft_model.checkpoint import CONFIG_NAME, WEIGHTS_NAME, checkpoint_dir, load_belief
from pipelines.probe import METRICS, format_probe
from pipelines.rl import ORACLE, ORACLE_LABEL
from pipelines.run_dir import CHECKPOINTS

EVAL_NAME = "eval.json"
CARD_NAME = "README.md"
# What a model upload may contain (also passed to upload_folder as its allow-list).
UPLOAD_PATTERNS = ["*.json", "*.safetensors", CARD_NAME]

MODEL_DESCRIPTIONS = {
    "craft": "the CRAFT transformer (a causal state encoder and a causal reward decoder that "
             "meet in a one-step-shifted cross-attention)",
    "craft-sd": "the CRAFT transformer with a state decoder (trained to predict the next state, "
                "which reads actions)",
    "gru": "an action-free GRU over states and rewards",
    "varibad": "VariBAD's GRU encoder over states, actions and rewards",
}


@dataclass
class PushConfig:
    path: Path  # a LeRobot dataset root, or a belief run / checkpoint directory
    repo_id: str  # the hub repo to create or update: owner/name
    private: bool = False  # create the repo private (an existing repo keeps its visibility)

    def __post_init__(self) -> None:
        self.path = Path(self.path).expanduser()
        if not REPO_ID.match(self.repo_id):
            raise ValueError(f"--repo-id must be a hub repo id (owner/name), got "
                             f"{self.repo_id!r}")
        if not self.path.exists() and REPO_ID.match(str(self.path)):
            # a dataset repo id: where lerobot keeps it ($HF_LEROBOT_HOME/{repo_id} first)
            self.path = resolve_dataset(str(self.path))
        if not self.path.exists():
            raise ValueError(f"{self.path}: no such file or directory")

    @property
    def kind(self) -> str:
        return "dataset" if is_dataset_root(self.path) else "model"


@dataclass
class PushResult:
    kind: str  # dataset or model
    repo_id: str
    url: str
    files: list[str] = field(default_factory=list)  # what a model upload sent


def push(config: PushConfig) -> PushResult:
    """Send a dataset or a belief model to the hub; hub errors become one-line ValueErrors."""
    if config.kind == "dataset":
        return push_dataset(config.path, config.repo_id, config.private)
    refuse_oracle(config.path)
    try:
        folder = build_model_folder(config.path, config.repo_id)
    except ValueError as e:
        if not checkpoint_like(config.path):
            raise ValueError(f"{config.path} is neither a LeRobot dataset (no meta/info.json) "
                             f"nor a belief checkpoint: {e}") from None
        raise
    try:
        files = sorted(p.name for p in folder.iterdir())
        url = upload_model_folder(folder, config.repo_id, config.private)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return PushResult("model", config.repo_id, url, files)


def refuse_oracle(path: Path) -> None:
    """An oracle's run (or one of its checkpoints) is never pushed: no belief, and its figures
    are an upper bound, not a result."""
    path = Path(path).resolve()
    for run in (path, path.parent.parent):  # RUN, or RUN/checkpoints/step-N
        config = run / "config.json"
        if config.is_file() and _read_json(config).get("belief") == ORACLE:
            raise ValueError(f"{run} is an {ORACLE_LABEL} run: its policy reads the hidden "
                             "goal, an upper bound for research, and it holds no belief "
                             "model; craft push sends belief models and datasets")


def checkpoint_like(path: Path) -> bool:
    """Whether ``path`` holds a config.json (itself, or in checkpoints/last/) at all."""
    path = path.parent if path.is_file() else path
    return any((p / CONFIG_NAME).is_file() for p in (path, path / CHECKPOINTS / "last"))


# -- datasets ------------------------------------------------------------------------------------

def open_dataset_for_push(root: Path, repo_id: str):
    """The LeRobotDataset to push, after refusing an unfinished ``craft collect`` output."""
    status = collection_status(root)
    if status is not None and not status.complete:
        raise ValueError(f"{root} is an unfinished collection ({status.committed} of "
                         f"{status.total} meta-episodes written); finish it with craft collect "
                         "--resume before pushing")
    read_info(root)  # a malformed meta/info.json is named here, not deep inside lerobot
    try:
        return open_dataset(root, repo_id)
    except Exception as e:  # noqa: BLE001 - lerobot's many error types, reported in one line
        raise ValueError(f"{root} cannot be opened as a LeRobot dataset: "
                         f"{e.__class__.__name__}: {_first_line(e)}") from None


def push_dataset(root: Path, repo_id: str, private: bool = False) -> PushResult:
    silence_lerobot_logging()
    dataset = open_dataset_for_push(root, repo_id)
    try:
        dataset.push_to_hub(private=private, tags=["craft"])
    except Exception as e:  # noqa: BLE001 - the hub's many error types, reported in one line
        raise hub_error(repo_id, e) from None
    from huggingface_hub import constants

    return PushResult("dataset", repo_id, f"{constants.ENDPOINT}/datasets/{repo_id}")


# -- belief models -------------------------------------------------------------------------------

@dataclass
class ModelSource:
    """A belief checkpoint and what its run recorded about it."""

    checkpoint: Path  # holds config.json and model.safetensors
    run: Path | None  # the run directory, when the checkpoint sits in RUN/checkpoints/
    run_config: dict | None  # RUN/config.json
    eval: dict | None  # the eval.json that describes this checkpoint
    eval_note: str | None  # why there is none


def describe_source(path: str | Path) -> ModelSource:
    checkpoint = checkpoint_dir(path).resolve()
    run = None
    if checkpoint.parent.name == CHECKPOINTS and (checkpoint.parent.parent /
                                                  "config.json").is_file():
        run = checkpoint.parent.parent
    run_config = _read_json(run / "config.json") if run is not None else None
    # a bare checkpoint (e.g. a hub snapshot) may hold its own eval.json; a run's is RUN/eval.json
    eval_path = (checkpoint if run is None else run) / EVAL_NAME
    evaluation, note = None, (f"no {EVAL_NAME} beside the checkpoint" if run is None
                              else f"the run has no {EVAL_NAME}")
    if eval_path.is_file():
        evaluation = _read_json(eval_path)
        step = checkpoint.name.removeprefix("step-")
        if run is not None and (not step.isdigit() or evaluation.get("step") != int(step)):
            described = evaluation.get("step")
            note = (f"the run's {EVAL_NAME} describes "
                    f"{'an unknown step' if described is None else f'step {described}'}, not "
                    f"{checkpoint.name}")
            evaluation = None
    return ModelSource(checkpoint, run, run_config, evaluation,
                       None if evaluation is not None else note)


def build_model_folder(path: str | Path, repo_id: str) -> Path:
    """A new temporary folder holding exactly what a model push sends; the caller removes it.

    The checkpoint is loaded first (the same checks as ``load_belief`` on the hub copy), then
    its config.json and model.safetensors are copied byte for byte, beside eval.json (when it
    describes this checkpoint) and the model card.
    """
    source = describe_source(path)
    belief = load_belief(source.checkpoint)
    folder = Path(tempfile.mkdtemp(prefix="craft-push-"))
    try:
        for name in (CONFIG_NAME, WEIGHTS_NAME):
            shutil.copyfile(source.checkpoint / name, folder / name)
        if source.eval is not None:
            (folder / EVAL_NAME).write_text(json.dumps(source.eval, indent=2) + "\n")
        meta = _read_json(source.checkpoint / CONFIG_NAME)
        (folder / CARD_NAME).write_text(model_card(repo_id, meta, belief.uses_actions, source))
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return folder


def upload_model_folder(folder: Path, repo_id: str, private: bool = False) -> str:
    """Create the model repo if needed and send ``folder`` in one commit; returns its URL."""
    from huggingface_hub import HfApi

    api = HfApi()  # the token of the usual login, read by huggingface_hub itself
    try:
        api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
        api.upload_folder(repo_id=repo_id, folder_path=folder, repo_type="model",
                          allow_patterns=UPLOAD_PATTERNS,
                          commit_message="Upload CRAFT belief model (craft push)")
    except Exception as e:  # noqa: BLE001 - the hub's many error types, reported in one line
        raise hub_error(repo_id, e) from None
    return f"{api.endpoint}/{repo_id}"


def hub_error(repo_id: str, error: Exception) -> ValueError:
    """One line saying why the hub refused, with a login hint when no token is configured."""
    from huggingface_hub import get_token

    hint = "" if get_token() is not None else (
        " (no hub token found: log in with `hf auth login` or set HF_TOKEN)")
    return ValueError(f"cannot push to {repo_id}: the hub gave {error.__class__.__name__}: "
                      f"{_first_line(error)}{hint}")


# -- the model card ------------------------------------------------------------------------------

def model_card(repo_id: str, meta: dict, uses_actions: bool, source: ModelSource) -> str:
    """README.md of a model repo: what the model is, its configuration, its data, its figures.

    Written for people; loading never reads it (see craft_model.checkpoint).
    """
    model_type, config = meta["model_type"], meta["config"]
    inputs = "states, actions and rewards" if uses_actions else "states and rewards only"
    lines = [
        "---",
        "library_name: craft",
        "tags:",
        *(f"- {tag}" for tag in dict.fromkeys(("craft", "belief-model",
                                               "meta-reinforcement-learning", model_type))),
        "---",
        "",
        f"# {repo_id}",
        "",
        f"A CRAFT belief model of type `{model_type}`: "
        f"{MODEL_DESCRIPTIONS.get(model_type, model_type)}. It reads {inputs} and infers "
        f"which task a robot faces, as a Gaussian belief (mean and standard deviation) of "
        f"{config.get('latent_dim')} dimensions.",
        "",
        "## Configuration",
        "",
        f"`config.json` (format `{meta['format']}` version {meta['version']}), field `config`:",
        "",
        "| field | value |",
        "|---|---|",
        *(f"| `{k}` | {_value(v)} |" for k, v in config.items()),
        "",
        "## Training",
        "",
        *_training_lines(source),
        "",
        *_trained_on_lines(meta.get("trained_on")),
        "",
        "## Evaluation",
        "",
        *_evaluation_lines(source),
        "",
        "## How to load",
        "",
        "```python",
        "from craft_model import arrival_rewards, load_belief",
        "",
        f'belief = load_belief("{repo_id}")  # downloaded once, then read from the cache',
        "# states [B,T,S], next_rewards and resets [B,T]"
        + (", actions [B,T,A]" if uses_actions else "") + " -> mu, std [B,T,latent]",
        "mu, std = belief.infer(states, arrival_rewards(next_rewards, resets), resets"
        + (", actions)" if uses_actions else ")"),
        "```",
        "",
        "```bash",
        f"craft finetune --out runs/from-hub --belief {model_type} --belief-init {repo_id} "
        "--belief-mode frozen",
        f"craft probe {repo_id} DATASET",
        "```",
        "",
        "With `HF_HUB_OFFLINE=1` the cached copy loads without a network call.",
        "",
        "## Files",
        "",
        "`config.json` (the model type and configuration) and `model.safetensors` (weights and "
        "normalisation statistics) are all that loading reads; "
        + ("`eval.json` holds the figures above. " if source.eval is not None else "")
        + "No pickled file is part of this model.",
        "",
    ]
    return "\n".join(lines)


def _training_lines(source: ModelSource) -> list[str]:
    step = source.checkpoint.name
    cfg = source.run_config
    if cfg is not None and "datasets" in cfg:  # craft pretrain
        data = cfg.get("data", {})
        rows = [
            ("run", f"`craft pretrain`, checkpoint `{step}`"),
            ("datasets", ", ".join(_source_ref(d) for d in cfg["datasets"])),
            ("columns", f"state `{cfg.get('state_key')}`, reward `{cfg.get('reward_key')}`"),
            ("frames", _value(data.get("frames"))),
            ("contexts", f"{_value(data.get('contexts'))} ({_value(data.get('train_contexts'))} "
                         f"train, {_value(data.get('val_contexts'))} validation: held-out "
                         f"variations, fraction {_value(cfg.get('val_fraction'))})"),
            ("context length", f"{_value(data.get('context_len'))} tokens"),
            ("objective", f"ELBO, decode `{cfg.get('decode')}`"),
            ("optimiser", f"Adam, lr {_value(cfg.get('lr'))}, {_value(cfg.get('steps'))} steps "
                          f"of {_value(cfg.get('batch_size'))} contexts, seed "
                          f"{_value(cfg.get('seed'))}"),
            ("tasks", ", ".join(data.get("tasks", [])) or "-"),
        ]
    elif cfg is not None and "belief_mode" in cfg:  # craft finetune: its belief as it stands
        init = cfg.get("belief_init")
        rows = [
            ("run", f"`craft finetune` (online PPO meta-training), checkpoint `{step}`; the "
                    "policy is not part of this repo"),
            ("belief mode", f"`{cfg['belief_mode']}`"
             + (f", initialised from {_source_ref(init)}" if init else "")
             + (" (frozen: these are the initial weights, unchanged)"
                if cfg["belief_mode"] == "frozen" else "")),
            ("benchmark", f"{cfg.get('benchmark')}, first {_value(cfg.get('variations'))} "
                          f"variations per training task"),
            ("frames", _value(cfg.get("frames"))),
            ("meta-episodes", f"{_value(cfg.get('num_envs'))} environments x "
                              f"{_value(cfg.get('episodes_per_meta'))} episodes x "
                              f"{_value(cfg.get('max_steps'))} steps"),
            ("seed", _value(cfg.get("seed"))),
            ("tasks", ", ".join(cfg.get("tasks", [])) or "-"),
        ]
    else:
        return [f"No run configuration was found beside this checkpoint (`{step}`): the data "
                "it was trained on is not recorded."]
    return ["| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)]


def _trained_on_lines(record: dict | None) -> list[str]:
    """The tasks and splits the belief was trained on, as its config.json records them."""
    if not record:
        return ["Pretraining tasks unknown: this checkpoint has no `trained_on` record, so "
                "`craft evaluate` cannot tell which test tasks it has seen."]
    rows = [f"| {task} | {', '.join(splits)} |" for task, splits in record["tasks"].items()]
    return ["Trained on these tasks (`trained_on` in `config.json`; `craft evaluate` refuses to "
            "score a test task listed here with the split `test` or `unknown`):", "",
            "| task | splits |", "|---|---|", *rows]


def _evaluation_lines(source: ModelSource) -> list[str]:
    ev = source.eval
    if ev is None:
        return [f"No evaluation figures: {source.eval_note}."]
    lines: list[str] = []
    validation = ev.get("validation")
    if isinstance(validation, dict):
        lines += [f"Validation ELBO terms on {_value(ev.get('val_contexts'))} held-out contexts "
                  f"({_value(ev.get('val_variations'))} variations):", "",
                  "| term | value |", "|---|---|",
                  *(f"| {k} | {_value(v)} |" for k, v in validation.items()), ""]
    probe = ev.get("probe")
    if isinstance(probe, dict):
        lines += ["Linear probes of the latent on the held-out variations (`craft probe`):", "",
                  "```", format_probe(_int_positions(probe)), "```"]
    elif ev.get("probe_skipped"):
        lines.append(f"Probes skipped: {ev['probe_skipped']}")
    return lines or ["`eval.json` holds no validation or probe figures."]


def _int_positions(probe: dict) -> dict:
    """A probe table read back from JSON (position keys as strings) as format_probe takes it."""
    out = dict(probe)
    for key in (*METRICS, "contexts", "variations"):
        if isinstance(probe.get(key), dict):
            out[key] = {int(p): v for p, v in probe[key].items()}
    return out


def _source_ref(name: str) -> str:
    """A dataset or checkpoint as training was given it (a hub id or a relative path); an
    absolute path by its last component only, so no machine path goes into a public card."""
    path = Path(name).expanduser()
    return f"`{path.name}` (local)" if path.is_absolute() else f"`{name}`"


def _value(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() and abs(v) < 1e15 else f"{v:.4g}"
    if isinstance(v, int) and not isinstance(v, bool):
        return f"{v:,}"
    if isinstance(v, list | tuple | dict):
        return f"`{json.dumps(v)}`"
    return str(v)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None


def _first_line(error: Exception) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else ""
