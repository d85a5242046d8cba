"""Each accommodation of lerobot restores what it replaced, and outside the lerobot versions it
was written for falls back to lerobot's own path or refuses."""

from __future__ import annotations

import json
import logging

import lerobot.datasets.aggregate as aggregate
import lerobot.datasets.dataset_writer as dataset_writer
import numpy as np
import pyarrow.parquet as pq
import pytest
from packaging.version import Version

from craft_data import lerobot_compat
from craft_data.frames import data_files
from craft_data.lerobot_io import collection_features, create_dataset, save_episode_arrays


@pytest.fixture
def lerobot_version(monkeypatch):
    """Set the lerobot version the compat module sees (and forget its once-only warnings)."""
    monkeypatch.setattr(lerobot_compat, "_warned", set())
    real = lerobot_compat.installed_version

    def pretend(version: str) -> None:
        monkeypatch.setattr(lerobot_compat, "installed_version", lambda dist: Version(version)
                            if dist == "lerobot" else real(dist))
    return pretend


def columns(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "observation.state": rng.standard_normal((n, 3)).astype(np.float32),
        "observation.goal": rng.standard_normal((n, 3)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "next.reward": rng.random(n).astype(np.float32),
        "next.done": np.arange(n) == n - 1, "next.success": rng.random(n) > 0.5,
        "variation_index": np.full(n, seed), "meta_episode_index": np.full(n, seed),
        "episode_in_meta": np.zeros(n, np.int64), "action_noise": np.zeros(n, np.float32),
    }


def tiny(root, episodes=2, lerobots_own=False, seed=0):
    ds = create_dataset(root, "local/t", collection_features(3, 2, True))
    for i in range(episodes):
        cols = columns(6, seed + i)
        if lerobots_own:  # frame by frame, nothing of ours in between
            for t in range(6):
                ds.add_frame({"task": f"task-{i % 2}", **{
                    k: np.asarray(v[t]).reshape(ds.features[k]["shape"])
                    for k, v in cols.items()}})
            ds.save_episode()
        else:
            save_episode_arrays(ds, f"task-{i % 2}", cols)
    ds.finalize()
    return ds


def test_fast_writes_restore_what_they_replace(tmp_path):
    ds = create_dataset(tmp_path / "ds", "local/t", collection_features(3, 2, True))
    original, lookup = dataset_writer.embed_images, ds.meta.get_task_index
    with lerobot_compat.fast_state_only_writes(ds):
        assert dataset_writer.embed_images is not original
        assert ds.meta.get_task_index != lookup
    assert dataset_writer.embed_images is original
    assert "get_task_index" not in vars(ds.meta) and ds.meta.get_task_index == lookup
    # restored after an exception in the block too
    with pytest.raises(RuntimeError), lerobot_compat.fast_state_only_writes(ds):
        raise RuntimeError
    assert dataset_writer.embed_images is original and "get_task_index" not in vars(ds.meta)


def test_fast_writes_keep_the_task_memo_between_episodes(tmp_path):
    ds = tiny(tmp_path / "ds", episodes=3)
    assert lerobot_compat._task_index_memos[ds.meta] == {"task-0": 0, "task-1": 1}


def test_fast_writes_fall_back_outside_their_versions(tmp_path, lerobot_version, caplog):
    lerobot_version("0.7.0")
    ds = create_dataset(tmp_path / "probe", "local/t", collection_features(3, 2, True))
    original = dataset_writer.embed_images
    with caplog.at_level(logging.WARNING, "craft_data.lerobot_compat"):
        for _ in range(2):
            with lerobot_compat.fast_state_only_writes(ds):
                assert dataset_writer.embed_images is original
                assert "get_task_index" not in vars(ds.meta)
    assert sum("fast_state_only_writes" in r.message for r in caplog.records) == 1
    # lerobot's writer all the way: even the fingerprint its embedding map stamps is there
    tiny(tmp_path / "ours")
    tiny(tmp_path / "lerobot", lerobots_own=True)
    for ours, theirs in zip(data_files(tmp_path / "ours"), data_files(tmp_path / "lerobot"),
                            strict=True):
        a, b = pq.read_table(ours), pq.read_table(theirs)
        meta_a, meta_b = (json.loads(t.schema.metadata[b"huggingface"]) for t in (a, b))
        assert set(meta_a) == set(meta_b) == {"info", "fingerprint"}
        assert meta_a["info"] == meta_b["info"] and a.equals(b)
    for name in ("info.json", "stats.json"):
        assert json.loads((tmp_path / "ours" / "meta" / name).read_text()) == json.loads(
            (tmp_path / "lerobot" / "meta" / name).read_text())


def test_video_backend_named_only_for_its_versions(lerobot_version):
    assert lerobot_compat.video_backend() == lerobot_compat.VIDEO_BACKEND
    lerobot_version("0.5.9")
    assert lerobot_compat.video_backend() is None  # lerobot's own default


def test_quiet_aggregation_restores_tqdm(capfd):
    real = aggregate.tqdm
    with lerobot_compat.quiet_aggregation():
        assert aggregate.tqdm is not real
        bar = aggregate.tqdm.tqdm([1, 2, 3], desc="a bar")
        assert bar.disable and list(bar) == [1, 2, 3]
    assert aggregate.tqdm is real
    assert "a bar" not in capfd.readouterr().err


def test_quiet_aggregation_falls_back_outside_its_versions(lerobot_version):
    real = aggregate.tqdm
    lerobot_version("0.7.0")
    with lerobot_compat.quiet_aggregation():
        assert aggregate.tqdm is real  # lerobot's bars, nothing replaced


def test_aggregation_is_quiet_and_reads_as_the_writer(tmp_path, capfd):
    roots = [tmp_path / "a", tmp_path / "b"]
    tiny(roots[0], seed=0)
    tiny(roots[1], seed=2)
    capfd.readouterr()
    lerobot_compat.aggregate_as_the_writer_writes("local/t", roots, tmp_path / "merged")
    assert "Copy data" not in capfd.readouterr().err
    merged = data_files(tmp_path / "merged")
    assert pq.read_schema(merged[0]).equals(pq.read_schema(data_files(roots[0])[0]))
    # the index columns' stats are those of all four episodes, not of one shard's two
    stats = json.loads((tmp_path / "merged" / "meta" / "stats.json").read_text())
    assert stats["episode_index"]["max"] == [3] and stats["index"]["max"] == [23]


def test_aggregation_refuses_outside_its_versions(tmp_path, lerobot_version):
    roots = [tmp_path / "a"]
    tiny(roots[0])
    lerobot_version("0.7.0")
    with pytest.raises(ValueError, match="lerobot"):
        lerobot_compat.aggregate_as_the_writer_writes("local/t", roots, tmp_path / "merged")
    assert not (tmp_path / "merged").exists()  # refused before aggregating anything
