"""``--belief-kv-dtype``: explicit dtypes, and ``auto``'s choice by timing on the machine."""

from __future__ import annotations

import pytest
import torch
from conftest import tiny_sizes

from craft_model import build_belief
from pipelines.rl.rollout import kv_dtype, kv_dtype_name


def craft():
    return build_belief("craft", state_dim=39, **tiny_sizes("craft")).eval()


def timed_as(belief, costs: dict, calls: list):
    """``belief.time_step`` replaced by fixed seconds per dtype, recording what it was asked."""
    def time_step(rows, position, dtype=None, repeats=5):
        calls.append((rows, position, dtype))
        return costs[dtype]
    belief.time_step = time_step
    return belief


def test_explicit_names_and_unknown_ones():
    assert kv_dtype("bfloat16") is torch.bfloat16 and kv_dtype("float32") is torch.float32
    with pytest.raises(ValueError, match="valid: auto, bfloat16, float32"):
        kv_dtype("float16")
    assert [kv_dtype_name(d) for d in (torch.bfloat16, torch.float32, None)] == [
        "bfloat16", "float32", None]


def test_auto_takes_the_faster_timed_in_the_middle_of_the_context():
    calls = []
    slow_bf16 = timed_as(craft(), {torch.bfloat16: 2e-3, torch.float32: 1e-3}, calls)
    assert kv_dtype("auto", slow_bf16, rows=4, tokens=600) is torch.float32
    # both dtypes timed in turn, at the middle of the meta-episode, for its rows
    assert {(rows, position) for rows, position, _ in calls} == {(4, 300)}
    assert [d for *_, d in calls[:2]] == [torch.bfloat16, torch.float32] and len(calls) == 6
    fast_bf16 = timed_as(craft(), {torch.bfloat16: 1e-3, torch.float32: 2e-3}, [])
    assert kv_dtype("auto", fast_bf16, rows=4, tokens=600) is torch.bfloat16
    # level within KV_TIE (a timing's noise between two starts): bfloat16, half the memory
    for bf16 in (1.02e-3, 1.2e-3):
        level = timed_as(craft(), {torch.bfloat16: bf16, torch.float32: 1e-3}, [])
        assert kv_dtype("auto", level, rows=4, tokens=600) is torch.bfloat16


def test_auto_times_a_real_step_and_has_nothing_to_choose_without_a_cache():
    assert kv_dtype("auto", craft(), rows=2, tokens=40) in (torch.bfloat16, torch.float32)
    gru = build_belief("gru", state_dim=39, **tiny_sizes("gru"))
    assert kv_dtype("auto", gru, rows=2, tokens=40) is None
    assert kv_dtype("auto", None) is None
