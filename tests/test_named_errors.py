"""Broken input files are one line that names the file and what is wrong, exit code 2, and
nothing is written."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from conftest import invoke_craft

from craft_data.frames import data_files
from pipelines.push import PushConfig, push


@pytest.fixture
def broken_copy(small_collection, tmp_path) -> Path:
    copy = tmp_path / "data" / "broken"
    shutil.copytree(small_collection, copy)
    return copy


def one_line_error(*args) -> str:
    result = invoke_craft(*args)
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_a_truncated_parquet_file_is_named(broken_copy, tmp_path):
    data = data_files(broken_copy)[0]
    content = data.read_bytes()
    data.write_bytes(content[: len(content) // 2])  # a copy cut short: no footer
    for args in (["info", broken_copy],
                 ["pretrain", broken_copy, "--out", tmp_path / "runs" / "pre", "--steps", "1"]):
        line = one_line_error(*args)
        assert f"{data} is not a readable parquet file (truncated or corrupt" in line
    assert not (tmp_path / "runs").exists()  # nothing written, not even the parent


def test_a_malformed_info_json_is_named(broken_copy, tmp_path):
    info = broken_copy / "meta" / "info.json"
    info.write_text('{"codebase_version": "v3.0",\n')
    for args in (["info", broken_copy],
                 ["pretrain", broken_copy, "--out", tmp_path / "runs" / "pre", "--steps", "1"],
                 ["export-mcap", broken_copy, tmp_path / "runs" / "out.mcap"]):
        line = one_line_error(*args)
        assert f"{info} is not valid JSON (" in line and "line 2 column 1" in line
    assert not (tmp_path / "runs").exists()
    with pytest.raises(ValueError, match=f"{info} is not valid JSON"):
        push(PushConfig(path=broken_copy, repo_id="someone/broken"))  # before any network

    info.write_text('["not", "an", "info", "object"]\n')
    assert 'no "features" object' in one_line_error("info", broken_copy)
