"""``craft export-mcap``: a LeRobot dataset (and a belief along it) as one MCAP file.

Writes a dataset's episodes one after another on one timeline (frame log time = the
episode's offset + its ``timestamp``), one JSON channel per signal with a JSON schema, and, with
a belief, its mean and std at every frame (run along each context as the model was trained:
the meta-episode where the dataset has one). Importing the export with the flags it records
(``import_flags``; ``craft import-mcap``, ``pipelines.mcap_import``) gives back the same states,
rewards, successes, episodes and tasks.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from craft_data.contexts import load_contexts
from craft_data.features import OBS_STATE, REWARD, SUCCESS
from craft_data.frames import read_columns, read_info, read_tasks
from craft_data.hub import resolve_dataset
from craft_data.mcap_io import JsonMcapWriter, number_array_schema
from craft_model import arrival_rewards, load_belief

# the topics, and the pause between episodes on the timeline (longer than the import's default
# gap, pipelines.mcap_import.DEFAULT_GAP_S, so a gap-split import cuts the episodes where they
# were)
TOPICS = {"state": "/craft/state", "reward": "/craft/reward", "success": "/craft/success",
          "episode": "/craft/episode", "belief": "/craft/belief"}
EXPORT_GAP_S = 2.0


def parse_episodes(text: str) -> tuple[int, ...]:
    """``"0,3"`` or ``"0,2-5"`` -> the episode indices, ascending, each once."""
    chosen: set[int] = set()
    try:
        for item in (x.strip() for x in text.split(",")):
            if not item:
                continue
            first, sep, last = item.partition("-")
            low, high = int(first), int(last) if sep else int(first)
            if low < 0 or high < low:
                raise ValueError
            chosen.update(range(low, high + 1))
    except ValueError:
        raise ValueError(f"--episodes takes episode indices and ranges joined by ',' "
                         f"(e.g. 0,3 or 2-5), got {text!r}") from None
    if not chosen:
        raise ValueError("--episodes names no episode")
    return tuple(sorted(chosen))


@dataclass
class ExportConfig:
    dataset: str  # a local LeRobot directory or a hub repo id
    out: Path  # a new .mcap file
    episodes: tuple[int, ...] | None = None  # episode indices; None: all
    belief: str | None = None  # a pretraining run, a checkpoint or a hub model id
    state_key: str = OBS_STATE
    reward_key: str = REWARD
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.dataset = str(self.dataset)
        self.out = Path(self.out)
        if self.out.exists():
            raise ValueError(f"{self.out} exists; choose another OUT")
        if self.episodes is not None:
            self.episodes = tuple(sorted({int(e) for e in self.episodes}))
            if not self.episodes or self.episodes[0] < 0:
                raise ValueError(f"--episodes must be indices >= 0, got {list(self.episodes)}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        d["episodes"] = None if self.episodes is None else list(self.episodes)
        return d


@dataclass(frozen=True)
class ExportResult:
    out: Path
    episodes: int
    frames: int
    messages: dict[str, int]  # topic -> messages written
    belief_dim: int | None
    import_flags: str  # the craft import-mcap flags that read the file back


def import_flags(fps: int, with_success: bool) -> str:
    """The ``craft import-mcap`` flags that read an export back into the same dataset."""
    flags = (f"--state-topic {TOPICS['state']} --state-field data "
             f"--reward-topic {TOPICS['reward']} --reward-field value")
    if with_success:
        flags += f" --success-topic {TOPICS['success']} --success-field value"
    return flags + f" --episode-topic {TOPICS['episode']} --task-field task --fps {fps}"


@torch.no_grad()
def belief_along_contexts(belief_path: str, root: Path, state_key: str, reward_key: str,
                          frames: np.ndarray, device: str) -> tuple[np.ndarray, np.ndarray]:
    """The belief's mean and std at every frame of ``root`` (N, L), NaN outside ``frames``.

    Each context (meta-episode, else episode: what ``craft pretrain`` trained on) holding one of
    ``frames`` is read whole by ``infer``; the model normalises with the statistics it was
    trained with.
    """
    belief = load_belief(belief_path, device=device)
    data = load_contexts([root], state_key, reward_key, with_actions=belief.uses_actions)
    if data.state_dim != belief.config.state_dim:
        raise ValueError(f"the dataset's {state_key} has {data.state_dim} dimensions, the "
                         f"belief reads {belief.config.state_dim}: is --state-key right?")
    dtype = belief.state_mean.dtype
    latent = belief.config.latent_dim
    mu_all = np.full((len(data.states), latent), np.nan, np.float32)
    std_all = np.full((len(data.states), latent), np.nan, np.float32)
    wanted = np.zeros(len(data.states), bool)
    wanted[frames] = True
    for c in range(data.num_contexts):
        span = slice(int(data.context_starts[c]),
                     int(data.context_starts[c] + data.context_lengths[c]))
        if not wanted[span].any():
            continue

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(array[None], device=belief.state_mean.device)

        resets = tensor(data.resets[span].copy())
        resets[:, 0] = True
        next_rewards = tensor(data.next_rewards[span]).to(dtype)
        actions = tensor(data.actions[span]).to(dtype) if belief.uses_actions else None
        mu, std = belief.infer(tensor(data.states[span]).to(dtype),
                               arrival_rewards(next_rewards, resets), resets, actions)
        mu_all[span] = mu[0].float().cpu().numpy()
        std_all[span] = std[0].float().cpu().numpy()
    return mu_all, std_all


def _schemas(state_dim: int, latent_dim: int | None) -> dict[str, dict]:
    where = {"episode_index": {"type": "integer"}, "frame_index": {"type": "integer"}}

    def schema(title: str, properties: dict) -> dict:
        return {"title": title, "type": "object", "properties": {**where, **properties},
                "required": [*where, *properties]}

    schemas = {
        "state": schema("craft.State", {"data": number_array_schema(
            "data", state_dim, "observation.state s_t")}),
        "reward": schema("craft.Reward", {"value": {
            "type": "number", "description": "next.reward: r_{t+1}, the outcome of the step "
                                             "from s_t"}}),
        "success": schema("craft.Success", {"value": {"type": "boolean"}}),
        "episode": {"title": "craft.EpisodeStart", "type": "object",
                    "description": "an episode starts at this log time",
                    "properties": {"episode_index": {"type": "integer"},
                                   "task": {"type": "string"}, "frames": {"type": "integer"}},
                    "required": ["episode_index", "task", "frames"]},
    }
    if latent_dim is not None:
        schemas["belief"] = schema("craft.Belief", {
            "mean": number_array_schema("mean", latent_dim, "belief mean mu_t"),
            "std": number_array_schema("std", latent_dim, "belief std sigma_t")})
    return schemas


def export_mcap(config: ExportConfig) -> ExportResult:
    """Write ``config.episodes`` of the dataset (and the belief along them) as one MCAP file."""
    root = resolve_dataset(config.dataset)
    info = read_info(root)
    fps = int(info["fps"])
    features = info["features"]
    with_success = SUCCESS in features
    keys = [config.state_key, config.reward_key, "episode_index", "frame_index", "timestamp",
            "task_index", *([SUCCESS] if with_success else [])]
    cols = read_columns(root, keys)
    episode = cols["episode_index"].reshape(-1)
    present = np.unique(episode)
    chosen = np.asarray(config.episodes if config.episodes is not None else present)
    absent = np.setdiff1d(chosen, present)
    if len(absent):
        raise ValueError(f"{config.dataset} has no episode {', '.join(map(str, absent[:10]))}; "
                         f"it has {len(present)} episodes ({present.min()}..{present.max()})")
    frames_of = {int(e): np.flatnonzero(episode == e) for e in chosen}
    selected = np.concatenate(list(frames_of.values()))
    mu = std = None
    if config.belief is not None:
        mu, std = belief_along_contexts(config.belief, root, config.state_key,
                                        config.reward_key, selected, config.device)
    tasks = read_tasks(root)
    states = cols[config.state_key].astype(np.float32).reshape(len(episode), -1)
    rewards = cols[config.reward_key].reshape(-1).astype(np.float32)
    timestamps = cols["timestamp"].reshape(-1).astype(np.float64)
    schemas = _schemas(states.shape[1], None if mu is None else mu.shape[1])
    if not with_success:
        schemas.pop("success")
    flags = import_flags(fps, with_success)

    config.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = config.out.with_name(f".{config.out.name}.tmp")
    try:
        with tmp.open("wb") as stream:
            writer = JsonMcapWriter(stream)
            for name, schema in schemas.items():
                writer.add_channel(TOPICS[name], schema)
            gap_ns = round(max(EXPORT_GAP_S, 10 / fps) * 1e9)
            cursor = 0
            for e, frames in frames_of.items():
                log_times = cursor + np.round(
                    (timestamps[frames] - timestamps[frames[0]]) * 1e9).astype(np.int64)
                task = tasks.get(int(cols["task_index"].reshape(-1)[frames[0]]), "")
                writer.write(TOPICS["episode"], log_times[0],
                             {"episode_index": e, "task": task, "frames": len(frames)})
                for t, (frame, log_time) in enumerate(zip(frames, log_times, strict=True)):
                    where = {"episode_index": e, "frame_index": t}
                    writer.write(TOPICS["state"], log_time,
                                 {**where, "data": states[frame].tolist()})
                    writer.write(TOPICS["reward"], log_time,
                                 {**where, "value": rewards[frame].item()})
                    if with_success:
                        writer.write(TOPICS["success"], log_time, {
                            **where, "value": bool(cols[SUCCESS].reshape(-1)[frame])})
                    if mu is not None:
                        writer.write(TOPICS["belief"], log_time, {
                            **where, "mean": mu[frame].tolist(), "std": std[frame].tolist()})
                cursor = int(log_times[-1]) + gap_ns
            writer.add_metadata("craft_export", {
                "dataset": config.dataset, "fps": str(fps), "import_flags": flags,
                "episodes": ",".join(map(str, frames_of)), "belief": config.belief or "",
                "state_key": config.state_key, "reward_key": config.reward_key,
                "state_names": json.dumps(features[config.state_key].get("names")),
                "config": json.dumps(config.to_json())})
            writer.finish()
        if config.out.exists():
            raise ValueError(f"{config.out} appeared while exporting; choose another OUT")
        os.replace(tmp, config.out)
    finally:
        tmp.unlink(missing_ok=True)
    return ExportResult(out=config.out, episodes=len(frames_of), frames=len(selected),
                        messages=dict(writer.counts),
                        belief_dim=None if mu is None else int(mu.shape[1]),
                        import_flags=flags)
