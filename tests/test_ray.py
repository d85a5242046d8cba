"""--backend ray on a real local Ray instance (2 CPUs, started here): collection shards merged
with lerobot's aggregation into the local dataset, a worker and a driver killed mid-collection,
and environment actors that give the local numbers."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import REPO, invoke_craft, tiny_sizes
from test_vector_env import STEP_FIELDS, lockstep_trace, pipelined_trace

from craft_data.benchmarks import load_benchmark
from craft_data.frames import data_files, read_columns
from craft_data.shards import finished_shards
from craft_data.vector_env import Assignment, MetaVectorEnv, RayVectorEnv
from pipelines.collect import CollectConfig, collect

ray = pytest.importorskip("ray", reason="the cluster extra: pip install '.[cluster]'")

# one task, 2 variations x 3 meta-episodes x 2 episodes of 25 steps: 6 shards of one
# meta-episode each with 2 workers
TINY = dict(benchmark="reach-v3", split="train", variations=2, meta_episodes=3,
            episodes_per_meta=2, max_steps=25, seed=1)
FLAGS = ["--benchmark", "reach-v3", "--split", "train", "--variations", "2", "--meta-episodes",
         "3", "--episodes-per-meta", "2", "--max-steps", "25", "--seed", "1", "--workers", "2",
         "--quiet"]
TOTAL = 6


@pytest.fixture(scope="module")
def ray_address():
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "ds"
    collect(CollectConfig(out=out, workers=1, **TINY), show_progress=False)
    return out


def parquet_rows(root: Path, pattern: str) -> pa.Table:
    return pa.concat_tables(pq.read_table(p) for p in sorted(root.glob(pattern)))


def assert_same_dataset(ray_root: Path, local_root: Path) -> None:
    """Every column of every frame, and the meta that matters, as the local run wrote them."""
    assert not (ray_root / ".craft").exists()
    a, b = (pa.concat_tables(pq.read_table(f) for f in data_files(r))
            for r in (ray_root, local_root))
    assert a.schema == b.schema  # the writer's fixed-size lists and datasets metadata
    assert a.to_pylist() == b.to_pylist()
    for rel in ("meta/info.json", "meta/craft_collection.json"):
        assert json.loads((ray_root / rel).read_text()) == json.loads(
            (local_root / rel).read_text())
    tasks = [parquet_rows(r, "meta/tasks.parquet").to_pandas() for r in (ray_root, local_root)]
    assert tasks[0].equals(tasks[1])
    episodes = [parquet_rows(r, "meta/episodes/chunk-*/file-*.parquet") for r in
                (ray_root, local_root)]
    assert episodes[0].column_names == episodes[1].column_names
    for name in episodes[1].column_names:
        x, y = episodes[0].column(name).to_pylist(), episodes[1].column(name).to_pylist()
        if name.startswith("stats/"):  # lerobot shifts a shard's stats: float rounding
            np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float),
                                       rtol=1e-9, atol=1e-9, err_msg=name)
        else:
            assert x == y, name
    stats = [json.loads((r / "meta" / "stats.json").read_text()) for r in (ray_root, local_root)]
    assert stats[0].keys() == stats[1].keys()
    for key in stats[1]:
        for stat in stats[1][key]:
            np.testing.assert_allclose(stats[0][key][stat], stats[1][key][stat], rtol=1e-7,
                                       atol=1e-9, err_msg=f"{key} {stat}")


def assert_each_meta_episode_once(root: Path) -> None:
    cols = read_columns(root, ["meta_episode_index", "episode_index"])
    counts = np.bincount(cols["meta_episode_index"].reshape(-1))
    assert list(counts) == [2 * 25] * TOTAL
    assert list(np.unique(cols["episode_index"])) == list(range(2 * TOTAL))


def pretrain_losses(dataset: Path, out: Path) -> list:
    from pipelines.pretrain import PretrainConfig, pretrain

    run = pretrain(PretrainConfig(datasets=[str(dataset)], out=out, steps=2, batch_size=2,
                                  log_every=1, checkpoint_every=2, val_windows=2,
                                  device="cpu", model=tiny_sizes("craft"), show_progress=False))
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [(x.get("step"), x.get("loss"), x.get("reward_mse")) for x in lines]


def test_a_ray_collection_is_the_local_dataset(ray_address, reference, tmp_path):
    out = tmp_path / "ray"
    result = collect(CollectConfig(out=out, workers=2, backend="ray", **TINY),
                     show_progress=False)
    assert result.meta_episodes == TOTAL and result.frames == TOTAL * 50
    assert_same_dataset(out, reference)
    info = [json.loads(invoke_craft("info", root, "--json").stdout) for root in (out, reference)]
    assert {k: v for k, v in info[0].items() if k != "path"} == {
        k: v for k, v in info[1].items() if k != "path"}
    assert pretrain_losses(out, tmp_path / "pre-ray") == pretrain_losses(reference,
                                                                          tmp_path / "pre-local")
    again = collect(CollectConfig(out=out, workers=2, backend="ray", resume=True, **TINY),
                    show_progress=False)
    assert again.meta_episodes == 0


def _parent(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat.rpartition(")")[2].split()[1])


def shard_worker_pids() -> list[int]:
    """This test's Ray worker processes running a collection shard (Ray titles them
    ray::TASK_NAME; the raylet that starts them is a child of this process)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        with contextlib.suppress(OSError, ValueError, IndexError):
            if not (proc / "cmdline").read_bytes().startswith(b"ray::collect_shard"):
                continue
            ancestor = int(proc.name)
            while ancestor > 1 and ancestor != os.getpid():
                ancestor = _parent(ancestor)
            if ancestor == os.getpid():
                pids.append(int(proc.name))
    return pids


def test_a_worker_killed_mid_collection_is_rerun_and_nothing_counts_twice(
        ray_address, reference, tmp_path):
    out = tmp_path / "ray"
    outcome: dict = {}

    def run() -> None:
        try:
            outcome["result"] = collect(CollectConfig(out=out, workers=2, backend="ray", **TINY),
                                        show_progress=False)
        except BaseException as e:  # noqa: BLE001 - re-raised in the test's thread
            outcome["error"] = e

    thread = threading.Thread(target=run)
    thread.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and thread.is_alive() and time.monotonic() < deadline:
        pids = shard_worker_pids()
        if pids:
            os.kill(pids[0], signal.SIGKILL)  # one of the two workers, in the middle of a shard
            killed = pids[0]
        time.sleep(0.005)
    thread.join(timeout=180)
    assert killed is not None, "the collection ended before a shard worker could be killed"
    assert "error" not in outcome, outcome.get("error")
    assert outcome["result"].meta_episodes == TOTAL
    assert_each_meta_episode_once(out)
    assert_same_dataset(out, reference)


def test_a_killed_driver_resumes_with_the_shards_it_had(ray_address, reference, tmp_path):
    out = tmp_path / "ray"
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "collect", str(out), *FLAGS,
                             "--backend", "ray", "--ray-address", ray_address], cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 150
        while not (out.exists() and finished_shards(out)):
            assert proc.poll() is None, f"finished before the kill: {proc.stderr.read()}"
            assert time.monotonic() < deadline
            time.sleep(0.005)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    done = finished_shards(out)
    assert 0 < sum(e - s for s, e in done) < TOTAL

    status = json.loads(invoke_craft("info", out, "--json").stdout)
    assert status["complete"] is False and status["resume"].endswith("--resume --backend ray")
    # the other backend, or other settings, are refused before anything changes
    result = invoke_craft("collect", out, *FLAGS, "--resume")
    assert result.exit_code == 2 and "started with --backend ray" in result.stderr
    flags = [x if x != "25" else "30" for x in FLAGS]
    result = invoke_craft("collect", out, *flags, "--backend", "ray", "--resume")
    assert result.exit_code == 2 and "max_steps 25 (asked 30)" in result.stderr
    assert finished_shards(out) == done

    resumed = collect(CollectConfig(out=out, workers=2, backend="ray", resume=True, **TINY),
                      show_progress=False)
    assert resumed.meta_episodes == TOTAL - sum(e - s for s, e in done)  # none run twice
    assert_each_meta_episode_once(out)
    assert_same_dataset(out, reference)


def test_finished_shards_are_merged_on_resume_and_not_run_again(reference, tmp_path):
    """Shards of any boundaries, all finished before a kill: --resume only merges them."""
    from craft_data.benchmarks import ACTION_DIM, STATE_DIM
    from craft_data.collection_store import SETTINGS_FILE
    from craft_data.lerobot_io import collection_features
    from craft_data.shards import create_sharded, write_shard
    from pipelines.collect import (
        collect_shard,
        collection_settings,
        load_tasks,
        meta_episode_specs,
    )

    out = tmp_path / "ray"
    config = CollectConfig(out=out, workers=2, backend="ray", resume=True, **TINY)
    tasks = load_tasks(config)
    create_sharded(out, config.repo_id, collection_features(STATE_DIM, ACTION_DIM, True),
                   SETTINGS_FILE, collection_settings(config, tasks))
    specs = meta_episode_specs(config, tasks)
    for start, end in [(0, 1), (1, 4), (4, 6)]:
        write_shard(out, start, end, collect_shard(specs[start:end], True, config.repo_id))
    assert collect(config, show_progress=False).meta_episodes == 0
    assert_same_dataset(out, reference)


@pytest.fixture(scope="module")
def tasks():
    return [*load_benchmark("reach-v3", "train", 3, 0), *load_benchmark("push-v3", "train", 3, 0)]


def env_trace(venv: MetaVectorEnv, steps: int = 14) -> list:
    rng = np.random.default_rng(0)
    trace = [venv.reset(), list(venv.tasks), venv.variations.copy()]
    for t in range(steps):
        step = venv.step(rng.uniform(-1, 1, (3, 4)))
        trace += [step.obs, step.reward, step.success, step.episode_end, step.meta_end,
                  step.final_obs, step.tasks, step.variations, step.goals]
        if step.meta_end.all():
            trace.append(venv.rng_states())
            trace.append(venv.reset() if t < 10 else venv.reset(
                [Assignment(1, 2, seed=5), Assignment(0, 1), Assignment(1, 0, seed=7)]))
    return trace


def test_ray_actors_step_groups_apart_as_local_processes_in_lockstep(ray_address, tasks):
    actions = np.random.default_rng(1).uniform(-1, 1, (8, 3, 4)).astype(np.float32)
    kwargs = dict(num_envs=3, workers=2, episodes_per_meta=2, max_steps=4, seed=2)
    with MetaVectorEnv(tasks, **kwargs) as local:
        expected = lockstep_trace(local, actions)
    with RayVectorEnv(tasks, **kwargs) as remote:
        got, _ = pipelined_trace(remote, actions, groups=2)
    for a, b in zip(got, expected, strict=True):
        for f in STEP_FIELDS:
            assert np.array_equal(a[f], b[f]), f


def test_ray_environment_actors_give_the_local_numbers(ray_address, tasks):
    kwargs = dict(num_envs=3, workers=2, episodes_per_meta=2, max_steps=3, seed=4)
    with MetaVectorEnv(tasks, **kwargs) as local:
        expected = env_trace(local)
        with pytest.raises(RuntimeError, match="an environment worker failed"):
            local.step(np.zeros((3, 7)))
    with RayVectorEnv(tasks, **kwargs) as remote:
        got = env_trace(remote)
        saved = remote.rng_states()
        first = remote.reset()
        remote.set_rng_states(saved)
        assert np.array_equal(remote.reset(), first)
        with pytest.raises(RuntimeError, match="an environment worker failed") as error:
            remote.step(np.zeros((3, 7)))
        assert "Traceback" in str(error.value)
    assert len(got) == len(expected)
    for x, y in zip(got, expected, strict=True):
        if isinstance(x, list) and x and isinstance(x[0], dict):
            assert json.dumps(x, default=str) == json.dumps(y, default=str)
        else:
            assert np.array_equal(np.asarray(x), np.asarray(y))


def test_evaluate_and_finetune_on_ray_match_local(ray_address, tmp_path):
    from pipelines.rl.evaluate import EvaluateConfig, evaluate
    from pipelines.rl.finetune import FinetuneConfig, finetune

    reports = {}
    for backend in ("local", "ray"):
        out = tmp_path / f"eval-{backend}"
        reports[backend] = evaluate(EvaluateConfig(
            out=out, agent="random", benchmark="reach-v3", split="all", variations=2,
            episodes_per_meta=1, max_steps=15, num_envs=2, workers=2, backend=backend,
            device="cpu", show_progress=False))
        assert json.loads((out / "config.json").read_text())["backend"] == backend
    assert reports["ray"]["tasks"] == reports["local"]["tasks"]

    metrics = {}
    for backend in ("local", "ray"):
        run = finetune(FinetuneConfig(
            out=tmp_path / f"ft-{backend}", belief="none", benchmark="reach-v3", frames=24,
            num_envs=2, episodes_per_meta=1, max_steps=12, workers=2, experience=False,
            checkpoint_every=1, backend=backend, device="cpu", show_progress=False))
        assert json.loads((run / "config.json").read_text())["backend"] == backend
        metrics[backend] = [{k: v for k, v in json.loads(x).items()
                             if "sps" not in k and not k.endswith("_s")}
                            for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert metrics["ray"] == metrics["local"] and "return" in metrics["ray"][0]


@pytest.mark.parametrize("args, message", [
    (["--backend", "spark"], "valid: local, ray"),
    (["--ray-address", "auto"], "--ray-address needs --backend ray"),
    (["--backend", "ray", "--ray-address", "head-node"], "takes auto or HOST:PORT"),
    (["--backend", "ray", "--ray-address", "127.0.0.1:1"], "cannot connect to Ray at"),
])
def test_backend_input_errors_are_one_line_exit_2(tmp_path, args, message):
    for command in (["collect", tmp_path / "out", "--benchmark", "reach-v3"],
                    ["evaluate", "--agent", "random", "--out", tmp_path / "report"],
                    ["finetune", "--out", tmp_path / "run", "--belief", "none"]):
        result = invoke_craft(*command, *args)
        assert result.exit_code == 2, result.output
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_without_ray_the_commands_say_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # how Python sees a package that is absent
    for command in (["collect", tmp_path / "out", "--benchmark", "reach-v3"],
                    ["evaluate", "--agent", "random", "--out", tmp_path / "report"],
                    ["finetune", "--out", tmp_path / "run", "--belief", "none"]):
        result = invoke_craft(*command, "--backend", "ray")
        assert result.exit_code == 2, result.output
        assert "pip install 'craft-belief[cluster]'" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
