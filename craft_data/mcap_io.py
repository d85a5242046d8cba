"""MCAP recordings of JSON messages, read and written with the ``mcap`` library.

Robot logs (Foxglove recordings, ROS 2 bags re-encoded to JSON) hold states, rewards and
episode markers as messages on topics, each at a log time (integer nanoseconds). Here:

- :func:`read_topics` reads the messages of some topics of one file, in log-time order, decoding
  JSON (a channel may carry a JSON schema or none: it is not needed to decode);
- a field is a dotted path into a message (``pose.position``, ``joints.0``); several paths joined
  by commas are concatenated in order; an object or array is read as its numeric leaves in
  document order (:func:`extract_fields`), with the leaf names kept (``pose.position.x``);
- :func:`nearest_within` aligns one topic's messages to another's by log time;
- :func:`episodes_by_markers` and :func:`episodes_by_gap` cut a stream of states into episodes;
- :class:`JsonMcapWriter` writes JSON channels with JSON schemas, as Foxglove reads them.

Every bad input (not an MCAP file, a topic or field that is not there, a value that is not a
number) raises :class:`McapInputError`, a ValueError whose message says what there is instead.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

MAX_LISTED = 40  # fields or topics named in an error message


class McapInputError(ValueError):
    """A recording, topic or field that cannot be read as asked."""


@dataclass
class TopicLog:
    """The messages of one topic in one file, in log-time order."""

    topic: str
    log_times: np.ndarray  # (M,) int64 nanoseconds, ascending
    messages: list[Any] | None  # decoded JSON, one per log time; None if read for times only

    def __len__(self) -> int:
        return len(self.log_times)


def _listed(names: Sequence[str]) -> str:
    shown = ", ".join(names[:MAX_LISTED])
    return shown + (f" (and {len(names) - MAX_LISTED} more)" if len(names) > MAX_LISTED else "")


def _open_error(path: Path, error: Exception) -> McapInputError:
    detail = str(error).splitlines()[0] if str(error) else ""
    return McapInputError(f"{path} is not a readable MCAP file "
                          f"({error.__class__.__name__}{': ' + detail if detail else ''})")


def file_topics(path: Path) -> list[str]:
    """Every topic of the file (from its summary, else by reading it through)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None and summary.channels:
                return sorted({c.topic for c in summary.channels.values()})
            return sorted({channel.topic for _, channel, _ in reader.iter_messages()})
    except Exception as e:  # noqa: BLE001 - the reader's many error types, reported in one line
        raise _open_error(path, e) from None


def read_topics(path: Path, decode: Sequence[str], times_only: Sequence[str] = ()
                ) -> dict[str, TopicLog]:
    """The messages of ``decode`` (JSON, decoded) and the log times of ``times_only`` topics.

    Raises :class:`McapInputError` if the file is not MCAP, a topic is not in it (the error lists
    the topics there are), a ``decode`` topic is not JSON-encoded or a message is not JSON.
    """
    path = Path(path)
    wanted = list(dict.fromkeys([*decode, *times_only]))
    times: dict[str, list[int]] = {t: [] for t in wanted}
    raw: dict[str, list[bytes]] = {t: [] for t in decode}
    encodings: dict[str, str] = {}
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            for _schema, channel, message in reader.iter_messages(topics=wanted,
                                                                  log_time_order=False):
                encodings.setdefault(channel.topic, channel.message_encoding)
                times[channel.topic].append(message.log_time)
                if channel.topic in raw:
                    if channel.message_encoding != MessageEncoding.JSON:
                        raise McapInputError(
                            f"{channel.topic} in {path} is encoded as "
                            f"{channel.message_encoding!r}; only JSON-encoded messages are read")
                    raw[channel.topic].append(message.data)
    except McapInputError:
        raise
    except Exception as e:  # noqa: BLE001 - the reader's many error types, reported in one line
        raise _open_error(path, e) from None
    if any(t not in encodings for t in wanted):  # absent, or a channel without messages
        topics = file_topics(path)
        missing = [t for t in wanted if t not in topics]
        if missing:
            raise McapInputError(f"{path} has no topic {', '.join(missing)}; its topics are: "
                                 f"{_listed(topics) if topics else '(none)'}")
    logs = {}
    for topic in wanted:
        log_times = np.asarray(times[topic], np.int64)
        order = np.argsort(log_times, kind="stable")
        messages = None
        if topic in raw:
            messages = []
            for i in order:
                try:
                    messages.append(json.loads(raw[topic][i]))
                except (json.JSONDecodeError, UnicodeDecodeError) as e:
                    raise McapInputError(f"a message of {topic} in {path} (log time "
                                         f"{log_times[i]} ns) is not JSON: {e}") from None
        logs[topic] = TopicLog(topic, log_times[order], messages)
    return logs


# -- fields --------------------------------------------------------------------------------------

MISSING = object()


def parse_field_paths(text: str, option: str) -> tuple[str, ...]:
    """``"pose.position,joints.0"`` -> ``("pose.position", "joints.0")``."""
    paths = tuple(p.strip() for p in text.split(","))
    if not text.strip() or any(not p or any(not part for part in p.split(".")) for p in paths):
        raise ValueError(f"{option} takes dotted field paths joined by ',' "
                         f"(e.g. pose.position,joints.0), got {text!r}")
    return paths


def lookup_field(message: Any, parts: Sequence[str]) -> Any:
    """The value at the path ``parts`` (``["joints", "0"]``) of a decoded message, or
    ``MISSING``."""
    value = message
    for part in parts:
        if isinstance(value, dict):
            if part not in value:
                return MISSING
            value = value[part]
        elif isinstance(value, list):
            if not part.isdigit() or int(part) >= len(value):
                return MISSING
            value = value[int(part)]
        else:
            return MISSING
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float)  # bool is an int: true/false read as 1/0


def _kind(value: Any) -> str:
    if isinstance(value, dict):
        return "object"
    if isinstance(value, list):
        return f"list of {len(value)}"
    if value is None:
        return "null"
    return "number" if _is_number(value) else type(value).__name__


def describe_fields(message: Any, prefix: str = "") -> list[str]:
    """The field paths of a message, for error messages: ``pose.position.x``, ``joints (list
    of 7)``, ``name (str)``."""
    if isinstance(message, dict):
        out = []
        for key, value in message.items():
            out += describe_fields(value, f"{prefix}.{key}" if prefix else str(key))
        return out or [f"{prefix} (empty object)"]
    if isinstance(message, list):
        if all(_is_number(v) for v in message):
            return [f"{prefix} (list of {len(message)})"]
        out = []
        for i, value in enumerate(message):
            out += describe_fields(value, f"{prefix}.{i}")
        return out
    return [prefix if _is_number(message) else f"{prefix} ({_kind(message)})"]


def _numeric_leaves(value: Any, path: str) -> list[str] | None:
    """The paths of the numbers under ``value`` in document order; None if any leaf is not."""
    if _is_number(value):
        return [path]
    if isinstance(value, dict | list) and len(value):
        items = value.items() if isinstance(value, dict) else enumerate(value)
        leaves = []
        for key, child in items:
            sub = _numeric_leaves(child, f"{path}.{key}")
            if sub is None:
                return None
            leaves += sub
        return leaves
    return None


def extract_fields(log: TopicLog, paths: Sequence[str], source: str | Path,
                   option: str = "field") -> tuple[np.ndarray, list[str]]:
    """The numbers at ``paths`` of every message of ``log``, concatenated in order.

    Returns (values (M, D) float64, the D leaf names). The leaves are fixed by the first
    message; every message must have them all, as finite numbers.
    """
    if not len(log):
        raise McapInputError(f"{log.topic} has no messages in {source}")
    first = log.messages[0]
    leaves: list[str] = []
    for path in paths:
        value = lookup_field(first, path.split("."))
        if value is MISSING:
            raise McapInputError(
                f"{log.topic} has no {option} {path!r}; its first message (in {source}) has the "
                f"fields: {_listed(describe_fields(first))}")
        found = _numeric_leaves(value, path)
        if found is None:
            raise McapInputError(f"{option} {path!r} of {log.topic} is not numeric: the first "
                                 f"message (in {source}) holds {_kind(value)} "
                                 f"{_short(value)}")
        leaves += found
    parts = [leaf.split(".") for leaf in leaves]
    values = np.empty((len(log), len(leaves)), np.float64)
    for i, message in enumerate(log.messages):
        for j, leaf_parts in enumerate(parts):
            value = lookup_field(message, leaf_parts)
            if not _is_number(value):
                what = "has no" if value is MISSING else f"holds {_kind(value)} in"
                raise McapInputError(
                    f"a message of {log.topic} in {source} (log time {log.log_times[i]} ns) "
                    f"{what} {option} {leaves[j]!r}, which the first message has as a number")
            if not math.isfinite(value):
                raise McapInputError(
                    f"{option} {leaves[j]!r} of {log.topic} in {source} is {value} at log time "
                    f"{log.log_times[i]} ns; only finite numbers can be trained on")
            values[i, j] = value
    return values, leaves


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


# -- time ----------------------------------------------------------------------------------------

def nearest_within(times: np.ndarray, targets: np.ndarray, tolerance_ns: int) -> np.ndarray:
    """For each of ``times``, the index of the nearest of the ascending ``targets`` within
    ``tolerance_ns`` (inclusive; a tie goes to the earlier), else -1. (len(times),) int64."""
    times = np.asarray(times, np.int64)
    targets = np.asarray(targets, np.int64)
    if len(targets) == 0:
        return np.full(len(times), -1, np.int64)
    after = np.searchsorted(targets, times, side="left")  # first target >= time
    before = np.clip(after - 1, 0, len(targets) - 1)
    after_c = np.clip(after, 0, len(targets) - 1)
    d_before = np.where(after > 0, times - targets[before], np.iinfo(np.int64).max)
    d_after = np.where(after < len(targets), targets[after_c] - times, np.iinfo(np.int64).max)
    best = np.where(d_before <= d_after, before, after_c)
    return np.where(np.minimum(d_before, d_after) <= tolerance_ns, best, -1).astype(np.int64)


def episodes_by_markers(times: np.ndarray, marker_times: np.ndarray) -> np.ndarray:
    """Episode number of each state: a marker message starts a new episode at its log time
    (a state at exactly that time is the new episode's first). (len(times),) int64."""
    return np.searchsorted(np.sort(np.asarray(marker_times, np.int64)),
                           np.asarray(times, np.int64), side="right").astype(np.int64)


def episodes_by_gap(times: np.ndarray, gap_ns: int) -> np.ndarray:
    """Episode number of each (ascending) state: more than ``gap_ns`` since the previous state
    starts a new episode. (len(times),) int64."""
    times = np.asarray(times, np.int64)
    return np.r_[0, np.cumsum(np.diff(times) > gap_ns)].astype(np.int64)


# -- writing -------------------------------------------------------------------------------------

class JsonMcapWriter:
    """An MCAP file of JSON messages, each channel with a JSON schema (as Foxglove reads it)."""

    def __init__(self, stream: IO[bytes]) -> None:
        self._writer = Writer(stream)
        self._writer.start(profile="", library="craft")
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def add_channel(self, topic: str, schema: dict) -> None:
        schema_id = self._writer.register_schema(
            name=schema.get("title", topic), encoding=SchemaEncoding.JSONSchema,
            data=json.dumps(schema).encode())
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id)
        self._sequence[topic] = 0
        self.counts[topic] = 0

    def write(self, topic: str, log_time_ns: int, message: dict) -> None:
        """One message; floats from numpy's ``tolist()`` round-trip exactly (shortest repr)."""
        data = json.dumps(message, separators=(",", ":")).encode()
        self._writer.add_message(self._channels[topic], log_time=int(log_time_ns), data=data,
                                 publish_time=int(log_time_ns), sequence=self._sequence[topic])
        self._sequence[topic] += 1
        self.counts[topic] += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def finish(self) -> None:
        self._writer.finish()


def number_array_schema(title: str, length: int, description: str) -> dict:
    """A JSON schema property: an array of exactly ``length`` numbers."""
    return {"type": "array", "items": {"type": "number"}, "minItems": length,
            "maxItems": length, "description": description, "title": title}
