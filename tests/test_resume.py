"""kill -9 at any moment, then --resume: exactly the dataset of an uninterrupted run."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from conftest import craft_killed_when, invoke_craft

from pipelines.collect import CollectConfig, collect

# 6 meta-episodes of 120 frames, a commit every 2: kills land between and inside commits.
KILL = dict(benchmark="reach-v3", split="train", variations=3, meta_episodes=2,
            episodes_per_meta=2, max_steps=60, seed=3)
COMMIT_EVERY = 200
FLAGS = ["--benchmark", "reach-v3", "--split", "train", "--variations", "3", "--meta-episodes",
         "2", "--episodes-per-meta", "2", "--max-steps", "60", "--seed", "3",
         "--commit-every", str(COMMIT_EVERY), "--workers", "2", "--quiet"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "ds"
    collect(CollectConfig(out=out, workers=1, commit_every_frames=COMMIT_EVERY, **KILL),
            show_progress=False)
    return out


def dataset_contents(root: Path) -> dict:
    """Everything a reader can see: every file's parsed content, by relative path."""
    contents = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        if path.is_dir():
            continue
        if path.suffix == ".parquet":
            contents[rel] = pq.read_table(path).to_pylist()
        else:
            contents[rel] = json.loads(path.read_text())
    return contents


def uncommitted_data_file(out: Path) -> bool:
    commits = sorted((out / ".craft" / "commits").glob("[0-9]*/manifest.json"))
    if not commits:
        return False
    files = json.loads(commits[-1].read_text())["files"]
    return any(str(p.relative_to(out)) not in files for p in (out / "data").rglob("*.parquet"))


KILL_POINTS = {
    # a finished meta-episode waits in staging
    "staged": lambda out: any((out / ".craft" / "staging").glob("me-*[0-9].npz")),
    # lerobot has an open, footer-less parquet file after the last commit
    "mid-write": uncommitted_data_file,
    # past a commit (the dataset was finalized and reopened for appending)
    "after-commit": lambda out: any((out / ".craft" / "commits").glob("00000[2-5]")),
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_kill_then_resume_gives_the_uninterrupted_dataset(tmp_path, reference, point):
    out = tmp_path / "ds"
    with craft_killed_when(["collect", out, *FLAGS], out,
                           lambda o: o.exists() and KILL_POINTS[point](o)):
        # the kill needs a fresh process; what follows runs the same commands in this one
        info = invoke_craft("info", out)
        assert "collection incomplete" in info.stdout
        assert "--resume" in info.stdout and "reach-v3" in info.stdout
        assert json.loads(invoke_craft("info", out, "--json").stdout)["complete"] is False

        resumed = invoke_craft("collect", out, *FLAGS, "--resume")
        assert resumed.exit_code == 0, resumed.output
    assert not (out / ".craft").exists()
    assert dataset_contents(out) == dataset_contents(reference)
