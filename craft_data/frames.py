"""Columns of a LeRobot v3.0 dataset read straight from its parquet files with pyarrow.

lerobot's ``hf_dataset`` converts frame by frame, where training and reports need whole
columns as contiguous arrays. Only the columns
asked for are read, so image and video columns are never decoded.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def read_info(root: Path) -> dict:
    """``meta/info.json``; a ValueError naming the file when it is not a LeRobot info object."""
    path = Path(root) / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err.msg} at line {err.lineno} column "
                         f"{err.colno})") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} cannot be read: {err}") from None
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise ValueError(f"{path} is not a LeRobot info.json (no \"features\" object)")
    return info


@contextlib.contextmanager
def naming_parquet_file(path: Path) -> Iterator[None]:
    """Turn pyarrow's error for a truncated or corrupt file, which names no file, into a
    ValueError that does."""
    try:
        yield
    except (pa.ArrowInvalid, OSError) as err:
        raise ValueError(f"{path} is not a readable parquet file (truncated or corrupt: "
                         f"{str(err).splitlines()[0]})") from None


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """One parquet file (``columns`` of it); errors name the file."""
    with naming_parquet_file(path):
        return pq.read_table(path, columns=columns)


def data_files(root: Path) -> list[Path]:
    return sorted((Path(root) / "data").glob("chunk-*/file-*.parquet"))


def column_to_numpy(column: pa.ChunkedArray) -> np.ndarray:
    """A parquet column as (N,) or (N, D) numpy; lists become 2-D arrays, lists of lists
    (lerobot's 2-D features, e.g. (K, 3)) too, flattened row by row to (N, K * 3)."""
    array = column.combine_chunks()
    if isinstance(array.type, pa.ExtensionType):  # datasets' Array2D, where it is registered
        array = array.storage
    n = len(array)
    if not (pa.types.is_fixed_size_list(array.type) or pa.types.is_list(array.type)):
        return array.to_numpy(zero_copy_only=False)
    while pa.types.is_fixed_size_list(array.type) or pa.types.is_list(array.type):
        array = array.flatten()
    return array.to_numpy(zero_copy_only=False).reshape(n, -1)


def read_columns(root: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """``columns`` of every frame, in frame ``index`` order. Missing columns raise a ValueError
    that names the columns there are."""
    files = data_files(root)
    if not files:
        raise ValueError(f"{root} has no data files (data/chunk-*/file-*.parquet)")
    with naming_parquet_file(files[0]):
        available = pq.read_schema(files[0]).names
    missing = [c for c in columns if c not in available]
    if missing:
        raise ValueError(f"{root} has no column {', '.join(missing)}; "
                         f"its columns are: {', '.join(available)}")
    wanted = list(dict.fromkeys([*columns, "index"]))
    table = pa.concat_tables(read_parquet(f, columns=wanted) for f in files)
    order = np.argsort(column_to_numpy(table["index"]), kind="stable")
    return {c: column_to_numpy(table[c])[order] for c in columns}


def read_tasks(root: Path) -> dict[int, str]:
    """task_index -> task string (lerobot keeps the strings in meta/tasks.parquet's index)."""
    table = read_parquet(Path(root) / "meta" / "tasks.parquet").to_pandas()
    return {int(i): str(task) for task, i in zip(table.index, table["task_index"], strict=True)}
