"""Our narrow accommodations of lerobot 0.6 against lerobot's unmodified writer."""

from __future__ import annotations

import json

import lerobot.datasets.dataset_writer as dataset_writer
import numpy as np
import pyarrow.parquet as pq

from craft_data.frames import data_files, read_columns
from craft_data.lerobot_io import (
    collection_features,
    create_dataset,
    fast_state_only_writes,
    open_dataset,
    save_episode_arrays,
)


def episode(rng, n=25):
    return {
        "observation.state": rng.standard_normal((n, 39)).astype(np.float32),
        "observation.goal": rng.standard_normal((n, 3)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        "next.reward": rng.random(n).astype(np.float32),
        "next.done": np.arange(n) == n - 1,
        "next.success": rng.random(n) > 0.5,
        "variation_index": np.full(n, 3), "meta_episode_index": np.zeros(n, np.int64),
        "episode_in_meta": np.zeros(n, np.int64), "action_noise": np.zeros(n, np.float32),
    }


def write(root, patched: bool, seed=0):
    ds = create_dataset(root, "local/t", collection_features(39, 4, True))
    rng = np.random.default_rng(seed)
    for i in range(3):
        columns = episode(rng)
        if patched:
            save_episode_arrays(ds, f"task-{i % 2}", columns)
        else:  # lerobot's own path, frame by frame, with nothing of ours in between
            for t in range(25):
                ds.add_frame({"task": f"task-{i % 2}", **{
                    k: np.asarray(v[t]).reshape(ds.features[k]["shape"]) for k, v in
                    columns.items()}})
            ds.save_episode()
    ds.finalize()


def test_fast_path_writes_what_lerobots_writer_writes(tmp_path):
    write(tmp_path / "ours", patched=True)
    write(tmp_path / "lerobot", patched=False)
    for ours, theirs in zip(data_files(tmp_path / "ours"), data_files(tmp_path / "lerobot"),
                            strict=True):
        a, b = pq.read_table(ours), pq.read_table(theirs)
        assert a.schema.equals(b.schema)
        # The same features metadata. The map we skip also stamps datasets' cache fingerprint
        # (a hash no reader uses) into it; that is the one difference.
        theirs_meta = json.loads(b.schema.metadata[b"huggingface"])
        assert set(theirs_meta) == {"info", "fingerprint"}
        assert json.loads(a.schema.metadata[b"huggingface"]) == {"info": theirs_meta["info"]}
        assert a.equals(b)
    for meta in ("info.json", "stats.json"):
        assert json.loads((tmp_path / "ours" / "meta" / meta).read_text()) == json.loads(
            (tmp_path / "lerobot" / "meta" / meta).read_text())
    ds = open_dataset(tmp_path / "ours")
    assert ds.num_episodes == 3 and ds[30]["task"] == "task-1"


def test_fast_path_only_without_images(tmp_path):
    original = dataset_writer.embed_images
    with_images = create_dataset(tmp_path / "img", "local/img", {
        "observation.image": {"dtype": "image", "shape": (8, 8, 3), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None}})
    with fast_state_only_writes(with_images):
        assert dataset_writer.embed_images is original
    assert "get_task_index" not in vars(with_images.meta)
    states_only = create_dataset(tmp_path / "st", "local/st", collection_features(39, 4, False))
    with fast_state_only_writes(states_only):
        assert dataset_writer.embed_images is not original
        assert "get_task_index" in vars(states_only.meta)
    # both are lerobot's own again after the block
    assert dataset_writer.embed_images is original
    assert "get_task_index" not in vars(states_only.meta)


def test_pyarrow_columns_match_lerobots_reader(tmp_path):
    write(tmp_path / "ds", patched=True, seed=1)
    cols = read_columns(tmp_path / "ds", ["observation.state", "next.reward", "next.success"])
    ds = open_dataset(tmp_path / "ds")
    for i in (0, 26, 74):
        assert np.array_equal(cols["observation.state"][i], ds[i]["observation.state"].numpy())
        assert cols["next.reward"][i] == ds[i]["next.reward"].item()
        assert cols["next.success"][i] == ds[i]["next.success"].item()
