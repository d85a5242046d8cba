"""``craft import-mcap``: robot recordings (MCAP) into a LeRobot dataset.

Reads JSON messages from MCAP files (``craft_data.mcap_io``): each state message is a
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
provenance of every episode in ``meta/craft_import.json``. ``pipelines.mcap_export`` writes
the other way.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from craft_data.features import DONE, OBS_STATE, REWARD, SUCCESS
from craft_data.lerobot_io import (
    FPS,
    create_dataset,
    recording_features,
    save_episode_arrays,
    silence_lerobot_logging,
)
from craft_data.mcap_io import (
    MISSING,
    McapInputError,
    TopicLog,
    episodes_by_gap,
    episodes_by_markers,
    extract_fields,
    lookup_field,
    nearest_within,
    parse_field_paths,
    read_topics,
)
from pipelines.output_lock import locks_output
from pipelines.run_dir import write_json

IMPORT_FILE = Path("meta/craft_import.json")
DEFAULT_GAP_S = 1.0
DEFAULT_TASK = "recording"
MIN_EPISODE_FRAMES = 2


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
