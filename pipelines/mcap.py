"""``craft import-mcap`` and ``craft export-mcap``: robot recordings in and out of LeRobot.

Import reads JSON messages from MCAP files (``craft_data.mcap_io``): each state message is a
frame; the reward (and success) message nearest to it in log time, within half a frame period
(1 / fps / 2), is that frame's ``next.reward`` (``next.success``): a reward logged with s_t is
the outcome of the step from s_t, LeRobot's convention. A state with no reward (or, given a
success topic, no success) in reach is dropped and counted. Episodes are cut where a message
arrives on ``episode_topic`` or, without one, where the states pause for more than
``episode_gap_s``; a file never shares an episode with another, and an episode of fewer than
two frames (no transition to learn from) is dropped and counted. Every file is read and checked
before anything is written; the dataset is built beside OUT and renamed into place, so a
failure leaves nothing. The result is an action-free LeRobot v3.0 dataset that ``craft
pretrain`` reads without flags (each episode is its own context), with the settings and the
provenance of every episode in ``meta/craft_import.json``.

Export writes a dataset's episodes one after another on one timeline (frame log time = the
episode's offset + its ``timestamp``), one JSON channel per signal with a JSON schema, and, with
a belief, its mean and std at every frame (run along each context as the model was trained:
the meta-episode where the dataset has one). Importing the export with the flags it records
(``import_flags``) gives back the same states, rewards, successes, episodes and tasks.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from craft_data.contexts import load_contexts
from craft_data.features import DONE, OBS_STATE, REWARD, SUCCESS
from craft_data.frames import read_columns, read_info, read_tasks
from craft_data.hub import resolve_dataset
from craft_data.lerobot_io import (
    FPS,
    create_dataset,
    recording_features,
    save_episode_arrays,
    silence_lerobot_logging,
)
from craft_data.mcap_io import (
    MISSING,
    JsonMcapWriter,
    McapInputError,
    TopicLog,
    episodes_by_gap,
    episodes_by_markers,
    extract_fields,
    lookup_field,
    nearest_within,
    number_array_schema,
    parse_field_paths,
    read_topics,
)
from craft_model import arrival_rewards, load_belief
from pipelines.output_lock import locks_output
from pipelines.run_dir import write_json

IMPORT_FILE = Path("meta/craft_import.json")
DEFAULT_GAP_S = 1.0
DEFAULT_TASK = "recording"
MIN_EPISODE_FRAMES = 2
# export: topics, and the pause between episodes on the timeline (longer than DEFAULT_GAP_S, so
# a gap-split import cuts the episodes where they were)
TOPICS = {"state": "/craft/state", "reward": "/craft/reward", "success": "/craft/success",
          "episode": "/craft/episode", "belief": "/craft/belief"}
EXPORT_GAP_S = 2.0


# -- import --------------------------------------------------------------------------------------

@dataclass
class ImportConfig:
    files: list[Path]
    out: Path  # a new LeRobot dataset directory
    state_topic: str
    state_field: str  # dotted paths joined by ',' (pose.position,joints.0), concatenated
    reward_topic: str
    reward_field: str  # one number
    success_topic: str | None = None
    success_field: str | None = None
    episode_topic: str | None = None  # each message starts an episode
    episode_gap_s: float | None = None  # else: a pause longer than this (default 1 s)
    task_field: str | None = None  # the task name, from the episode topic's messages
    task: str = DEFAULT_TASK  # the task of every episode (without task_field)
    fps: int = FPS  # the recording's frame rate: the dataset's fps and the alignment window
    repo_id: str = field(default="")

    def __post_init__(self) -> None:
        self.files = [Path(f) for f in self.files]
        self.out = Path(self.out)
        if not self.files:
            raise ValueError("import-mcap needs at least one FILE")
        for f in self.files:
            if not f.is_file():
                raise ValueError(f"{f} is not a file")
        if self.out.exists():
            raise ValueError(f"{self.out} exists; choose another OUT")
        for option, topic in (("--state-topic", self.state_topic),
                              ("--reward-topic", self.reward_topic)):
            if not topic:
                raise ValueError(f"{option} must name a topic")
        self.state_paths()
        self.reward_paths()
        if (self.success_topic is None) != (self.success_field is None):
            raise ValueError("--success-topic and --success-field go together")
        if self.success_field is not None:
            parse_field_paths(self.success_field, "--success-field")
        if self.episode_topic is not None and self.episode_gap_s is not None:
            raise ValueError("episodes split on --episode-topic or on --episode-gap-s, not both")
        if self.episode_gap_s is not None and not self.episode_gap_s > 0:
            raise ValueError(f"--episode-gap-s must be positive, got {self.episode_gap_s}")
        if self.task_field is not None:
            if self.episode_topic is None:
                raise ValueError("--task-field is read from the --episode-topic's messages; "
                                 "give --episode-topic")
            parse_field_paths(self.task_field, "--task-field")
        if not self.task.strip():
            raise ValueError("--task must not be empty")
        if self.fps < 1:
            raise ValueError(f"--fps must be at least 1, got {self.fps}")
        if not self.repo_id:
            self.repo_id = f"local/{self.out.name}"

    def state_paths(self) -> tuple[str, ...]:
        return parse_field_paths(self.state_field, "--state-field")

    def reward_paths(self) -> tuple[str, ...]:
        return parse_field_paths(self.reward_field, "--reward-field")

    @property
    def gap_s(self) -> float | None:
        """The pause that cuts episodes (None: the episode topic does)."""
        if self.episode_topic is not None:
            return None
        return DEFAULT_GAP_S if self.episode_gap_s is None else self.episode_gap_s

    @property
    def tolerance_ns(self) -> int:
        return round(1e9 / self.fps / 2)

    def to_json(self) -> dict:
        d = asdict(self)
        d["files"] = [str(f) for f in self.files]
        d["out"] = str(self.out)
        d["episode_gap_s"] = self.gap_s
        return d


@dataclass
class Recording:
    """What one file gives: its kept frames and their episode cuts."""

    path: Path
    states: np.ndarray  # (n, S) float32
    rewards: np.ndarray  # (n,) float32
    success: np.ndarray | None  # (n,) bool
    log_times: np.ndarray  # (n,) int64 ns
    episode: np.ndarray  # (n,) int64, ascending: episode number inside the file
    episode_tasks: list[str]  # task of episode number k
    state_names: list[str]
    messages: dict[str, int]  # topic -> messages read
    dropped_no_reward: int
    dropped_no_success: int
    state_periods: np.ndarray  # (m,) int64 ns between consecutive state messages


def _one_number(log: TopicLog, paths: tuple[str, ...], path: Path, option: str) -> np.ndarray:
    values, names = extract_fields(log, paths, path, option)
    if len(names) != 1:
        raise McapInputError(f"{option} must name one number; {','.join(paths)} of {log.topic} "
                             f"holds {len(names)}: {', '.join(names[:10])}")
    return values[:, 0]


def _marker_tasks(log: TopicLog, config: ImportConfig, path: Path) -> list[str]:
    """The task of each episode of a file: the default before the first marker, then the task
    each marker names (or the default without --task-field)."""
    if config.task_field is None:
        return [config.task] * (len(log) + 1)
    parts = config.task_field.split(".")
    tasks = [config.task]
    for i, message in enumerate(log.messages):
        value = lookup_field(message, parts)
        if value is MISSING or isinstance(value, dict | list) or value is None:
            raise McapInputError(
                f"a message of {log.topic} in {path} (log time {log.log_times[i]} ns) has no "
                f"text or number at --task-field {config.task_field!r}")
        tasks.append(str(value))
    return tasks


def read_recording(path: Path, config: ImportConfig) -> Recording:
    """One file's frames: states with their aligned rewards (and successes), episode cuts."""
    decode = [config.state_topic, config.reward_topic]
    if config.success_topic is not None:
        decode.append(config.success_topic)
    times_only = []
    if config.episode_topic is not None:
        (decode if config.task_field is not None else times_only).append(config.episode_topic)
    logs = read_topics(path, decode, times_only)
    state_log = logs[config.state_topic]
    states, names = extract_fields(state_log, config.state_paths(), path, "--state-field")
    times = state_log.log_times
    reward_log = logs[config.reward_topic]
    rewards = _one_number(reward_log, config.reward_paths(), path, "--reward-field")
    reward_at = nearest_within(times, reward_log.log_times, config.tolerance_ns)
    keep = reward_at >= 0
    dropped_no_reward = int((~keep).sum())
    success = None
    dropped_no_success = 0
    if config.success_topic is not None:
        success_log = logs[config.success_topic]
        success_values = _one_number(success_log, parse_field_paths(
            config.success_field, "--success-field"), path, "--success-field")
        success_at = nearest_within(times, success_log.log_times, config.tolerance_ns)
        dropped_no_success = int((keep & (success_at < 0)).sum())
        keep &= success_at >= 0
        success = success_values[success_at[keep]] != 0
    kept_times = times[keep]
    if config.episode_topic is not None:
        marker_log = logs[config.episode_topic]
        episode = episodes_by_markers(kept_times, marker_log.log_times)
        tasks = _marker_tasks(marker_log, config, path)
    else:
        episode = episodes_by_gap(kept_times, round(config.gap_s * 1e9))
        tasks = [config.task] * (int(episode.max(initial=0)) + 1)
    return Recording(
        path=Path(path), states=states[keep].astype(np.float32),
        rewards=rewards[reward_at[keep]].astype(np.float32), success=success,
        log_times=kept_times, episode=episode, episode_tasks=tasks, state_names=names,
        messages={t: len(log) for t, log in logs.items()},
        dropped_no_reward=dropped_no_reward, dropped_no_success=dropped_no_success,
        state_periods=np.diff(times))


@dataclass
class ImportedEpisode:
    task: str
    columns: dict[str, np.ndarray]  # every feature of the dataset, one row per frame
    source: dict  # file and log-time span, for meta/craft_import.json


@dataclass(frozen=True)
class ImportResult:
    out: Path
    files: int
    messages: dict[str, int]  # topic -> messages read, over all files
    frames: int
    episodes: int
    state_dim: int
    state_names: list[str]
    dropped_no_reward: int  # states without a reward within half a frame
    dropped_no_success: int  # states with a reward but no success within half a frame
    short_episodes: int  # episodes under MIN_EPISODE_FRAMES frames (one frame), left out
    state_rate_hz: float | None  # the median rate of the state messages
    seconds: float

    def to_json(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        return d


def _episodes(recording: Recording) -> tuple[list[ImportedEpisode], int]:
    """The file's episodes as dataset columns, and how many were too short to keep."""
    out, short = [], 0
    bounds = np.flatnonzero(np.r_[True, recording.episode[1:] != recording.episode[:-1], True])
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        n = stop - start
        if n < MIN_EPISODE_FRAMES:
            short += 1
            continue
        done = np.zeros(n, bool)
        done[-1] = True
        columns = {OBS_STATE: recording.states[start:stop],
                   REWARD: recording.rewards[start:stop], DONE: done}
        if recording.success is not None:
            columns[SUCCESS] = recording.success[start:stop]
        out.append(ImportedEpisode(
            task=recording.episode_tasks[int(recording.episode[start])], columns=columns,
            source={"file": str(recording.path), "frames": int(n),
                    "start_log_time_ns": int(recording.log_times[start]),
                    "end_log_time_ns": int(recording.log_times[stop - 1])}))
    return out, short


@locks_output
def import_mcap(config: ImportConfig) -> ImportResult:
    """Read ``config.files`` into the new LeRobot dataset ``config.out``; nothing is written
    unless every file reads."""
    silence_lerobot_logging()
    start = time.perf_counter()
    recordings = [read_recording(path, config) for path in config.files]
    names = recordings[0].state_names
    for recording in recordings[1:]:
        if recording.state_names != names:
            raise ValueError(f"the state fields of {recording.path} ({len(recording.state_names)}"
                             f": {', '.join(recording.state_names[:8])}) differ from those of "
                             f"{recordings[0].path} ({len(names)}: {', '.join(names[:8])})")
    episodes, short = [], 0
    for recording in recordings:
        found, too_short = _episodes(recording)
        episodes += found
        short += too_short
    messages: dict[str, int] = {}
    for recording in recordings:
        for topic, count in recording.messages.items():
            messages[topic] = messages.get(topic, 0) + count
    dropped = sum(r.dropped_no_reward for r in recordings)
    dropped_success = sum(r.dropped_no_success for r in recordings)
    if not episodes:
        raise ValueError(
            f"nothing to write: of {messages[config.state_topic]} states, {dropped} had no reward "
            f"within {config.tolerance_ns / 1e6:g} ms (half a frame at --fps {config.fps}) and "
            f"{dropped_success} no success, and no episode kept {MIN_EPISODE_FRAMES} frames")
    periods = np.concatenate([r.state_periods for r in recordings])
    periods = periods[periods > 0]
    rate = float(1e9 / np.median(periods)) if len(periods) else None
    result = ImportResult(
        out=config.out, files=len(recordings), messages=messages,
        frames=sum(len(e.columns[REWARD]) for e in episodes), episodes=len(episodes),
        state_dim=len(names), state_names=names, dropped_no_reward=dropped,
        dropped_no_success=dropped_success, short_episodes=short, state_rate_hz=rate,
        seconds=0.0)
    _write_dataset(config, names, episodes, result)
    return ImportResult(**{**asdict(result), "seconds": time.perf_counter() - start})


def _write_dataset(config: ImportConfig, names: list[str], episodes: list[ImportedEpisode],
                   result: ImportResult) -> None:
    """Build the dataset beside OUT, then rename it into place (no half-made OUT)."""
    building = config.out.with_name(f".{config.out.name}.craft-importing")
    shutil.rmtree(building, ignore_errors=True)
    config.out.parent.mkdir(parents=True, exist_ok=True)
    try:
        dataset = create_dataset(building, config.repo_id,
                                 recording_features(names, config.success_topic is not None),
                                 fps=config.fps, robot_type=None)
        for episode in episodes:
            save_episode_arrays(dataset, episode.task, episode.columns)
        dataset.finalize()
        write_json(building / IMPORT_FILE, {
            "settings": config.to_json(), "summary": result.to_json(),
            "episodes": [{"episode_index": i, "task": e.task, **e.source}
                         for i, e in enumerate(episodes)]})
        if config.out.exists():
            raise ValueError(f"{config.out} appeared while importing; choose another OUT")
        os.rename(building, config.out)
    finally:
        shutil.rmtree(building, ignore_errors=True)


# -- export --------------------------------------------------------------------------------------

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
