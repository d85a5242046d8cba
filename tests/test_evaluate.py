"""``craft evaluate`` on real MetaWorld environments and a real tiny finetune run."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from conftest import invoke_craft, tiny_sizes

from craft_data.benchmarks import load_benchmark
from craft_data.rollout import MetaEpisodeSpec, run_meta_episode
from craft_data.vector_env import Assignment, MetaVectorEnv
from craft_model import build_belief, save_belief
from pipelines.rl.checkpoints import load_policy
from pipelines.rl.evaluate import EvaluateConfig, evaluate
from pipelines.rl.finetune import FinetuneConfig, finetune
from pipelines.rl.official import OfficialAdapter, OfficialScale
from pipelines.rl.report import format_report
from pipelines.rl.rollout import PolicyActor, RandomActor, ScriptedActor, play
from pipelines.rl.scoring import METRICS, MetaEpisodeResult, meta_episode_seed, summarize

CPU = torch.device("cpu")
# reach-v3 with --split all: one train and one test "task" (ML1's test variations)
SMALL = dict(benchmark="reach-v3", split="all", variations=2, episodes_per_meta=2,
             max_steps=10, workers=1, device="cpu", show_progress=False)


def test_metrics_on_hand_made_records():
    def record(task, split, variation, returns, successes):
        return MetaEpisodeResult(task, split, variation, np.array(returns, float),
                                 np.array(successes, bool))

    report = summarize([
        record("a", "train", 0, [1.0, 3.0], [False, True]),  # S 0.5, R 2, S_f 1, R_f 3
        record("a", "train", 1, [5.0, 5.0], [True, True]),  # S 1, R 5, S_f 1, R_f 5
        record("b", "test", 0, [2.0, 0.0], [True, False]),  # S 0.5, R 1, S_f 0, R_f 0
    ])
    a, b = report["tasks"]["a"], report["tasks"]["b"]
    assert a["split"] == "train" and a["variations"] == 2 and a["episodes"] == 4
    assert a["success"] == 0.75 and a["success_std"] == 0.25
    assert a["return"] == 3.5 and a["return_std"] == 1.5
    assert a["final_success"] == 1.0 and a["final_return"] == 4.0 and a["final_return_std"] == 1
    assert a["final_minus_mean_success"] == 0.25 and a["final_minus_mean_success_std"] == 0.25
    assert a["final_minus_mean_return"] == 0.5 and a["final_minus_mean_return_std"] == 0.5
    assert b["final_minus_mean_success"] == -0.5 and b["final_minus_mean_return"] == -1.0
    assert b["success_std"] == 0.0
    # the split rows are means over tasks, as the paper's "Train Avg." and "Total Avg."
    assert report["train"]["return"] == 3.5 and report["test"]["return"] == 1.0
    assert report["total"]["return"] == 2.25 and report["total"]["tasks"] == 2
    assert set(report["total"]) == {"tasks", *METRICS}


def test_report_matches_a_hand_computation_from_the_rollouts(tmp_path):
    # 4 meta-episodes over 3 envs: the second batch is a partial one
    report = evaluate(EvaluateConfig(out=tmp_path / "random", agent="random", num_envs=3,
                                     seed=3, **SMALL))
    written = json.loads((tmp_path / "random" / "report.json").read_text())
    assert written == json.loads(json.dumps(report))
    assert set(report) == {"tasks", "train", "test", "total", "config", "timing"}
    assert set(report["tasks"]) == {"reach-v3", "reach-v3/test"}
    for row in report["tasks"].values():
        assert {"split", "success", "success_std", "return", "return_std", "final_success",
                "final_return"} <= set(row)
    assert report["config"]["agent"] == "random" and report["config"]["seed"] == 3
    assert report["timing"]["frames"] == 4 * 2 * 10

    # the same meta-episodes, one env at a time: the numbers do not depend on the batching
    tasks = list(load_benchmark("reach-v3", "all", 2, 0))
    by_hand = {}
    with MetaVectorEnv(tasks, num_envs=1, workers=1, episodes_per_meta=2, max_steps=10) as venv:
        for i, task in enumerate(tasks):
            per_variation = []
            for v in range(2):
                played = play(venv, RandomActor(),
                              [Assignment(i, v, meta_episode_seed(3, task, v))])
                returns = played.rewards[:, 0].reshape(2, 10).sum(1)
                success = played.success[:, 0].reshape(2, 10).any(1)
                per_variation.append((returns.mean(), success.mean(), returns[-1]))
            by_hand["reach-v3" if task.split == "train" else "reach-v3/test"] = per_variation
    for key, rows in by_hand.items():
        got = report["tasks"][key]
        mean_returns = [r for r, _, _ in rows]
        assert got["return"] == pytest.approx(np.mean(mean_returns), rel=1e-6)
        assert got["return_std"] == pytest.approx(np.std(mean_returns), rel=1e-5)
        assert got["success"] == pytest.approx(np.mean([s for _, s, _ in rows]))
        assert got["final_return"] == pytest.approx(np.mean([f for _, _, f in rows]), rel=1e-6)
    assert report["total"]["return"] == pytest.approx(
        np.mean([report["tasks"][k]["return"] for k in by_hand]))

    lines = (tmp_path / "random" / "meta_episodes.jsonl").read_text().splitlines()
    assert [(json.loads(x)["task"], json.loads(x)["variation"]) for x in lines] == [
        ("reach-v3", 0), ("reach-v3", 1), ("reach-v3/test", 50), ("reach-v3/test", 51)]
    assert json.loads((tmp_path / "random" / "config.json").read_text())["num_envs"] == 3


def test_scripted_agent_beats_random(tmp_path):
    reach = dict(SMALL, variations=1, episodes_per_meta=1, max_steps=60, num_envs=2)
    scripted = evaluate(EvaluateConfig(out=tmp_path / "s", agent="scripted", **reach))
    random = evaluate(EvaluateConfig(out=tmp_path / "r", agent="random", **reach))
    assert scripted["total"]["success"] == 1.0 > random["total"]["success"]
    assert scripted["total"]["return"] > random["total"]["return"]


def test_scripted_agent_solves_every_ml10_task(tmp_path):
    # 120 steps, not 500: on these variations the scripted policies first succeed by step 105
    report = evaluate(EvaluateConfig(out=tmp_path / "ml10", agent="scripted", benchmark="ML10",
                                     split="all", variations=2, episodes_per_meta=1,
                                     max_steps=120, workers=2, device="cpu",
                                     show_progress=False))
    ml10 = load_benchmark("ML10", "all", 2, 0)  # the evaluation's own (cached): its 15 tasks
    assert [t.name for t in ml10 if t.split == "train"] == list(ML10_TRAIN)
    assert [t.name for t in ml10 if t.split == "test"] == list(ML10_TEST)
    assert all(len(t.variations) == 2 for t in ml10)
    assert {k: v["split"] for k, v in report["tasks"].items()} == {t.name: t.split for t in ml10}
    assert {k: v["success"] for k, v in report["tasks"].items() if v["success"] < 0.95} == {}


def test_collections_scripted_meta_episodes_solve_every_ml10_task():
    """`craft collect`'s path (run_meta_episode), not the evaluation's vector env: 150 steps
    of the 500, since each scripted policy first succeeds by step 105. The benchmark is the
    one the test above built (cached in this process)."""
    failed = [t.name for t in load_benchmark("ML10", "all", 2, 0) if not run_meta_episode(
        MetaEpisodeSpec(index=0, task_name=t.name, variation_index=0, meta_episode=0,
                        task=t.variations[0], episodes=1, max_steps=150, noise=0.0,
                        policy="scripted", seed=0))["next.success"].any()]
    assert failed == []


ML10_TRAIN = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3",
              "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "sweep-v3",
              "basketball-v3")
ML10_TEST = ("drawer-open-v3", "door-close-v3", "shelf-place-v3", "sweep-into-v3",
             "lever-pull-v3")


def test_report_md_has_the_papers_tables_and_its_craft_column():
    results = [MetaEpisodeResult(name, split, v, np.array([10.0 * v, 20.0]),
                                 np.array([False, True]))
               for split, names in (("train", ML10_TRAIN), ("test", ML10_TEST))
               for name in names for v in range(2)]
    report = summarize(results)
    report["config"] = EvaluateConfig(out="unused", agent="scripted", variations=2,
                                      episodes_per_meta=2).to_json()
    report["timing"] = {"frames": 1, "wall_s": 1.0, "frames_per_s": 1.0}
    text = format_report(report)
    assert "## Return" in text and "## Success rate" in text
    assert "CRAFT, the paper's figures" in text
    lines = text.splitlines()
    # tasks as rows, train then test, with this evaluation's mean ± std beside the paper's
    assert "| Reach | 12.5 ± 2.5 | 3696.9 ± 136.0 |" in lines
    assert "| Lever Pull | 0.500 ± 0.000 | 0.007 ± 0.007 |" in lines
    assert lines.index("| Basketball | 12.5 ± 2.5 | 2545.5 ± 781.8 |") < lines.index(
        "| *test tasks* | | |") < lines.index("| Drawer Open | 12.5 ± 2.5 | 2143.4 ± 313.3 |")
    for row in ("| **Train Avg.** | 12.5 | 3166.8 |", "| **Test Avg.** | 12.5 | 916.82 |",
                "| **Total Avg.** | 12.5 | 2416.8 |", "| **Total Avg.** | 0.500 | 0.520 |",
                "| **Train Avg.** | 20.0 | +7.5 | 1.000 | +0.500 |"):
        assert row in lines, row


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A real craft finetune run (a tiny frozen CRAFT belief), evaluated during training too."""
    root = tmp_path_factory.mktemp("runs")
    torch.manual_seed(0)
    init = save_belief(build_belief("craft", state_dim=39, action_dim=4,
                                    **tiny_sizes("craft")), root / "belief")
    return finetune(FinetuneConfig(
        out=root / "tiny", belief="craft", belief_mode="frozen", belief_init=str(init),
        frames=48, benchmark="reach-v3", num_envs=2, episodes_per_meta=2, max_steps=12,
        workers=1, checkpoint_every=1, eval_every=1, eval_variations=1, experience=False,
        show_progress=False))


def test_finetune_eval_every_logs_the_evaluation(tiny_run):
    record = json.loads((tiny_run / "metrics.jsonl").read_text().splitlines()[-1])
    for split in ("train", "test"):
        for metric in METRICS:
            assert isinstance(record[f"eval_{split}_{metric}"], float), (split, metric)
        assert record[f"eval_{split}_task_success"].keys() == {"reach-v3"}
    assert record["step"] == 1 and record["frames"] == 48


def test_a_finetuned_run_is_evaluated_from_its_directory(tiny_run, tmp_path):
    result = invoke_craft("evaluate", tiny_run, "--out", tmp_path / "report", "--variations",
                          "1", "--workers", "1", "--num-envs", "2", "--device", "cpu",
                          "--quiet")
    assert result.exit_code == 0, result.output
    assert "report in" in result.stdout
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    config = report["config"]
    # defaults from the run: its benchmark, n_H and H
    assert (config["benchmark"], config["episodes_per_meta"], config["max_steps"]) == (
        "reach-v3", 2, 12)
    assert config["checkpoint"] == "step-0000001" and config["trained_frames"] == 48
    # --belief-kv-dtype auto: what it chose, timed here
    assert config["belief_kv_dtype"] == "auto"
    assert config["belief_kv_dtype_chosen"] in ("bfloat16", "float32")
    assert report["timing"]["frames"] == 2 * 2 * 12
    assert "`" + str(tiny_run) + "`" in (tmp_path / "report" / "report.md").read_text()


@pytest.mark.parametrize("step_groups", [1, 2])
def test_belief_context_spans_each_evaluated_meta_episode(tiny_run, step_groups):
    agent, belief = load_policy(tiny_run, CPU)
    assert belief is not None
    tasks = list(load_benchmark("reach-v3", "train", 3, 0))
    actor = PolicyActor(agent, belief, CPU)
    with MetaVectorEnv(tasks, num_envs=2, workers=1, episodes_per_meta=3, max_steps=6) as venv:
        with pytest.raises(ValueError, match="outside"):
            venv.reset([Assignment(0, 0), Assignment(0, 3)])  # reach has 3 variations here
        batches = [play(venv, actor, [Assignment(0, v, seed=v), Assignment(0, v + 1, seed=9)],
                        step_groups) for v in (0, 1)]
    resets = torch.zeros(2, 18, dtype=torch.bool)
    resets[:, ::6] = True
    for played in batches:
        states = torch.from_numpy(played.states).transpose(0, 1)
        rewards = torch.from_numpy(played.rewards).transpose(0, 1)
        arrival = torch.nn.functional.pad(rewards[:, :-1], (1, 0)).masked_fill(resets, 0.0)
        with torch.no_grad():
            mu, std = belief.infer(states, arrival, resets)
        stepped = torch.from_numpy(played.beliefs).transpose(0, 1)
        # one context over the meta-episode's 3 episodes, cleared for the next batch
        torch.testing.assert_close(stepped, torch.cat([mu, std], -1), atol=1e-5, rtol=1e-5)
        assert torch.all(stepped[:, 0, :5] == 0) and torch.all(stepped[:, 0, 5:] == 1)
    assert list(batches[1].variations) == [1, 2]


class RecordingAdapter(OfficialAdapter):
    """The adapter as metaworld drives it, keeping what it saw to check it afterwards."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.frames, self.step_rewards = [], []

    def step(self, timestep) -> None:
        self.step_rewards.append(float(timestep.reward[0]))
        super().step(timestep)

    def _act(self, observations):
        observations = np.asarray(observations)
        start = bool(self.episode_starts[0])
        actions = super()._act(observations)
        self.frames.append((observations[0, :39].astype(np.float32), start,
                            float(observations[0, 43]), self.decision.belief[0].copy()))
        return actions


def test_official_evaluation_keeps_the_context_across_its_resets(tiny_run):
    import metaworld
    from metaworld.evaluation import metalearning_evaluation

    agent, belief = load_policy(tiny_run, CPU)
    envs = metaworld.make_ml_envs("reach-v3", seed=0, meta_batch_size=1, split="test",
                                  vector_strategy="sync", terminate_on_success=True,
                                  task_select="pseudorandom", max_episode_steps=5,
                                  recurrent_info_in_obs=True,
                                  normalize_reward_in_recurrent_info=False)
    adapter = RecordingAdapter(PolicyActor(agent, belief, CPU), 1, 0)
    try:
        success, mean_return, per_task = metalearning_evaluation(
            adapter, envs, num_evals=1, adaptation_episodes=2, evaluation_episodes=1)
    finally:
        envs.close()
    assert 0.0 <= success <= 1.0 and np.isfinite(mean_return) and set(per_task) == {"reach-v3"}
    # adaptation: 2 episodes of 5 steps; scoring: one episode, which ends at success
    assert adapter.inits == 1 and 11 <= len(adapter.frames) <= 15
    states, starts, obs_rewards, stepped = (np.array(x) for x in zip(*adapter.frames, strict=True))
    assert starts.nonzero()[0].tolist() == [0, 5, 10]  # the episode resets metaworld made
    # the reward the observation carries is the Timestep's of the step before (float32)
    for t in (1, 2, 3, 4, 6, 7, 8, 9):
        assert obs_rewards[t] == pytest.approx(adapter.step_rewards[t - 1], rel=1e-6)
    # one context from init on, across both resets: each frame's belief is the one infer
    # gives on everything before it; scoring (t >= 10) starts from the adapted belief
    states[:, 36:39] = 0.0
    arrival = np.where(starts, 0.0, obs_rewards)
    with torch.no_grad():
        mu, std = belief.infer(torch.from_numpy(states)[None],
                               torch.from_numpy(arrival).float()[None],
                               torch.from_numpy(starts)[None])
    torch.testing.assert_close(torch.from_numpy(stepped), torch.cat([mu, std], -1)[0],
                               atol=1e-5, rtol=1e-5)
    assert not np.allclose(stepped[10, :5], 0.0)  # not the prior: the context was kept


def test_official_figures_go_into_the_report(tiny_run, tmp_path):
    report = evaluate(EvaluateConfig(
        out=tmp_path / "official", run=tiny_run, split="test", variations=1, workers=1,
        device="cpu", show_progress=False, official=True,
        official_scale=dict(num_evals=1, adaptation_episodes=1, evaluation_episodes=1,
                            meta_batch_size=1, total_tasks_per_cls=None)))
    official = report["official"]
    assert set(official) == {"success", "return", "task_success", "settings", "wall_s"}
    assert official["task_success"].keys() == {"reach-v3"}
    assert official["settings"]["max_episode_steps"] == 12
    markdown = (tmp_path / "official" / "report.md").read_text()
    assert "metalearning_evaluation" in markdown
    assert "(scored: episode 2 of each context)" in markdown


def test_official_scores_the_last_episodes_of_the_trained_context(tiny_run, tmp_path):
    """metaworld's default scores episodes 11-13; here the scored episodes end the n_H (2 in
    this run) the policy was trained on, and a longer context is refused unless asked."""
    scale = dict(num_evals=1, evaluation_episodes=1, meta_batch_size=1, total_tasks_per_cls=None)

    def config(**changes):
        return EvaluateConfig(out=tmp_path / "report", run=tiny_run, split="test",
                              official=True, official_scale={**scale, **changes})

    assert config().official_scale.adaptation_episodes == 1  # n_H 2 - 1 scored
    assert config().official_scale.scored() == "episode 2"
    with pytest.raises(ValueError, match="3 episodes of one context, more than the 2 the run "
                                         "was trained on; pass --official-scale "
                                         "allow_longer_context=true"):
        config(adaptation_episodes=2)
    assert config(adaptation_episodes=2, allow_longer_context=True
                  ).official_scale.context_len(12) == 36
    with pytest.raises(ValueError, match="3 scored episodes do not fit in the 2 episodes"):
        config(evaluation_episodes=3)


def bad_run_dirs(tiny_run, tmp_path):
    empty = tmp_path / "untrained"
    empty.mkdir()
    (empty / "config.json").write_text("{}")
    pretrained = tmp_path / "pretrained"
    (pretrained / "checkpoints" / "step-0000001").mkdir(parents=True)
    (pretrained / "checkpoints" / "last").symlink_to("step-0000001")
    wide = tmp_path / "wide"
    shutil.copytree(tiny_run, wide, symlinks=True)
    policy = wide / "checkpoints" / "last" / "policy_config.json"
    policy.write_text(json.dumps({**json.loads(policy.read_text()), "state_dim": 45}))
    return empty, pretrained, wide


def test_bad_input_is_one_line_and_exit_2_before_any_env(tiny_run, tmp_path):
    empty, pretrained, wide = bad_run_dirs(tiny_run, tmp_path)
    report = tmp_path / "report"
    cases = [
        ((empty,), "has no checkpoint"),
        ((pretrained,), "holds no policy"),
        ((wide,), "reads 45-d observations; MetaWorld observations are 39-d"),
        ((tiny_run, "--agent", "scripted"), "--agent scripted plays without a trained policy"),
        ((), "needs a RUN"),
        ((tiny_run, "--benchmark", "ML11"), "unknown benchmark"),
        ((tiny_run, "--max-steps", "6000"), "more than"),  # past the belief's context
        ((tiny_run, "--official", "--split", "test", "--benchmark", "MT50"), "MT50"),
        (("--agent", "scripted", "--official"), "hidden goal"),
    ]
    for args, message in cases:
        result = invoke_craft("evaluate", *args, "--out", report, "--quiet", "--variations", "1",
                              "--workers", "1")
        assert result.exit_code == 2, (args, result.output)
        assert message in result.stderr, (args, result.stderr)
        assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1
        assert "Traceback" not in result.output
    assert not report.exists()
    (report / "x").mkdir(parents=True)
    result = invoke_craft("evaluate", "--agent", "random", "--out", report)
    assert result.exit_code == 2 and "not empty" in result.stderr
    with pytest.raises(ValueError, match="num_evals must be an integer"):
        OfficialScale(num_evals=0)


def test_scripted_meta_episodes_played_in_the_workers_equal_stepped_ones():
    tasks = [*load_benchmark("reach-v3", "train", 2, 0), *load_benchmark("push-v3", "train", 2, 0)]
    assignments = [Assignment(0, 1, seed=3), Assignment(1, 0, seed=4), Assignment(1, 1, seed=5)]
    with MetaVectorEnv(tasks, num_envs=3, workers=2, episodes_per_meta=2, max_steps=40) as venv:
        whole = play(venv, ScriptedActor(), assignments)
        stepped = [play(venv, ScriptedActor(in_workers=False), assignments, groups)
                    for groups in (1, 2)]
        again = play(venv, ScriptedActor(), assignments)
    assert whole.states.shape == (80, 3, 39) and np.all(whole.states[:, :, 36:] == 0)
    for other in (*stepped, again):
        for name in ("states", "rewards", "success"):
            assert np.array_equal(getattr(whole, name), getattr(other, name)), name
        assert other.tasks == whole.tasks and np.array_equal(other.variations, whole.variations)
    assert whole.tasks == ["reach-v3", "push-v3", "push-v3"]
    assert not np.allclose(whole.rewards[:, 1], whole.rewards[:, 2])  # two push variations
