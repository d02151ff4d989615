"""evaluate, the resumable ``dipa run`` and the report, on the fast reach task."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.errors import DipaError
from dipa_cli.learning.policy import Policy
from dipa_cli.loop.run import RunConfig, read_experiment, record_experiment, run_experiment, run_steps_done
from dipa_cli.loop.steps import TrainIterationConfig, train_iteration
from dipa_cli.report.document import write_report
from dipa_cli.rollout.collect import CollectConfig, collect
from dipa_cli.rollout.evaluate import EvaluateConfig, _run_episode, evaluate
from dipa_cli.tasks.registry import load_task

TINY_TRAIN = {"epochs": 5, "patience": 5}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval") / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=4))
    train_iteration(TrainIterationConfig(dataset=root, iteration=1, seeds=2, train=TINY_TRAIN))
    return root


def test_evaluate_stores_metrics_and_rollouts(trained):
    m = evaluate(EvaluateConfig(dataset=trained, iteration=1, episodes=3, workers=2))
    assert m["episodes"] == 6 and m["training_seeds"] == [0, 1]
    assert 0 <= m["success_rate"] <= 1 and set(m["success_rate_per_seed"]) == {"0", "1"}
    stored = json.loads((trained / "dipa/evaluations/iter-001/metrics.json").read_text())
    assert stored["success_rate"] == m["success_rate"]
    import pyarrow.parquet as pq

    rollouts = pq.read_table(trained / "dipa/evaluations/iter-001/rollouts.parquet")
    assert rollouts.num_rows == sum(r["steps"] for r in m["per_episode"])
    assert set(rollouts.column_names) >= {"state", "action", "mode", "operator_mode", "episode", "training_seed"}
    again = evaluate(EvaluateConfig(dataset=trained, iteration=1, episodes=3, workers=1, name="again"))
    assert [r["steps"] for r in again["per_episode"]] == [r["steps"] for r in m["per_episode"]]


def test_lock_stepped_test_episodes_come_out_as_if_run_one_by_one(trained, monkeypatch):
    """Test episodes stepped together (an env taking the next episode when its own ends) give
    each episode's result and rollout of running it alone."""
    import pyarrow.parquet as pq

    import dipa_cli.rollout.evaluate as evaluate_module

    runs = {}
    for width in (1, 3):
        monkeypatch.setattr(evaluate_module, "LOCKSTEP_EPISODES", width)
        metrics = evaluate(EvaluateConfig(dataset=trained, iteration=1, episodes=7, workers=1,
                                          name=f"width-{width}"))
        rollouts = pq.read_table(trained / f"dipa/evaluations/width-{width}/rollouts.parquet")
        runs[width] = metrics["per_episode"], rollouts
    (alone, alone_rollouts), (together, together_rollouts) = runs[1], runs[3]
    assert len({r["steps"] for r in alone}) > 1  # episodes end at different steps
    assert together == alone
    assert together_rollouts.equals(alone_rollouts)


def test_evaluate_under_another_configuration_and_free_decoding(trained):
    m = evaluate(EvaluateConfig(dataset=trained, iteration=1, episodes=2, task_options={"max_steps": 10},
                                constrained=False, workers=1))
    assert m["task_config"]["max_steps"] == 10 and not m["constrained_decoding"]
    assert all(r["steps"] <= 10 for r in m["per_episode"])
    assert (trained / "dipa/evaluations/iter-001_max_steps-10_free/metrics.json").exists()


class AlwaysAdvance(Policy):
    """A stand-in learned system that switches mode at every step."""

    def decide_mode(self, state, mode, constrained=True):
        return (mode + 1) % 2

    def manual_action(self, state, mode):
        return np.zeros(3, np.float32)


class StayOperator:
    def reset(self, state, rng):
        pass

    def next_mode(self, state, mode):
        return mode


def test_first_wrong_switch_is_judged_against_the_operator():
    task = load_task("reach", max_steps=6)
    env = task.make_env()
    result, rollout = _run_episode(task, env, AlwaysAdvance(), StayOperator(), env_seed=1,
                                   rng=np.random.default_rng(0), constrained=True, stall_steps=10)
    assert result["first_wrong_switch"] == {"from": 0, "to": 1, "step": 0}
    assert result["disagreement_steps"] == result["steps"]
    assert result["mode_switches"] == result["steps"] - 1
    # the operator, asked in each visited state, always stays in the previous step's mode
    np.testing.assert_array_equal(rollout["operator_mode"][1:], rollout["mode"][:-1])


class StandStill(Policy):
    """A stand-in learned system that stays in the manual mode and does nothing for a while,
    then moves."""

    def __init__(self, wait: int):
        self.wait, self.calls = wait, 0

    def decide_mode(self, state, mode, constrained=True):
        return mode

    def manual_action(self, state, mode):
        self.calls += 1
        return np.zeros(3, np.float32) if self.calls <= self.wait else np.ones(3, np.float32)


def test_an_evaluation_with_another_stall_rule_is_stored_apart(tmp_path):
    default = EvaluateConfig(dataset=tmp_path, iteration=5)
    assert default.label == "iter-005"
    assert EvaluateConfig(dataset=tmp_path, iteration=5, stall_steps=0).label == "iter-005_stall-0"
    assert EvaluateConfig(dataset=tmp_path, iteration=5, stall_steps=0, constrained=False,
                          name="mine").label == "mine"


def test_a_stalled_episode_ends_early_as_a_failure():
    task = load_task("reach", max_steps=60)
    env = task.make_env()

    def run(system, stall_steps):
        return _run_episode(task, env, system, StayOperator(), env_seed=1, rng=np.random.default_rng(0),
                            constrained=True, stall_steps=stall_steps)[0]

    stalled = run(StandStill(wait=60), stall_steps=10)
    assert stalled["stalled"] and not stalled["success"]
    # it starts at rest: ten still steps end it, long before the limit
    assert stalled["steps"] == 10
    assert run(StandStill(wait=60), stall_steps=0) == {**stalled, "steps": 60, "stalled": False,
                                                       "steps_per_mode": [60, 0], "disagreement_steps": 0}
    # standing still for fewer steps than the rule allows is not a stall
    assert run(StandStill(wait=7), stall_steps=10)["steps"] > 17


def test_evaluate_without_policies_is_a_clear_error(tmp_path):
    root = tmp_path / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=1))
    result = CliRunner().invoke(cli, ["evaluate", "--dataset", str(root), "--iter", "1"])
    assert result.exit_code == 2 and "run `dipa train" in result.stderr


def small_run(out, **kw):
    return RunConfig(task="reach", methods=["dipa", "bc"], out=out, iterations=2, episodes=2, seeds=1,
                     test_episodes=2, train=TINY_TRAIN, workers=2, **kw)


def test_run_completes_and_a_second_run_redoes_nothing(tmp_path):
    config = small_run(tmp_path / "exp")
    summary = run_experiment(config)
    assert summary["steps_done_before"] == 0
    for run in config.runs():
        assert len(run_steps_done(tmp_path / "exp" / run.name, run, config)) == 2 * 4
    marks = {p: p.stat().st_mtime_ns for p in (tmp_path / "exp").rglob("*") if p.is_file()
             and "timing" not in p.name and "experiment" not in p.name and p.name != "protocol.json"}
    again = run_experiment(config)
    assert len(json.loads((tmp_path / "exp" / "protocol.json").read_text())["starts"]) == 2  # a resume is a start
    assert again["steps_done_before"] == again["steps_total"]
    assert all(p.stat().st_mtime_ns == t for p, t in marks.items())
    paths = write_report(tmp_path / "exp")
    md = paths["markdown"].read_text()
    assert "| dipa |" in md and "| bc |" in md and "Disturbance level" in md
    assert (paths["figures"] / "success_vs_iteration.png").stat().st_size > 1000
    assert "data:image/png;base64," in paths["html"].read_text()
    tables = json.loads((paths["tables"] / "tables.json").read_text())
    assert {"summary", "test-success-per-iteration"} <= set(tables)
    csv_rows = (paths["tables"] / "summary.csv").read_text().splitlines()
    assert len(csv_rows) == 1 + len(tables["summary"]["rows"]) == 3  # header, dipa, bc
    assert "k = 2" in tables["test-success-per-iteration"]["header"]
    assert "predicted-manual" in md and "slips" in md
    dims = md.split("## Last estimated Σ per action dimension")[1].split("\n## ")[0]
    assert "| dipa |" in dims and "| delta.x σ [cm] | delta.y σ [cm] |" in dims and "| bc |" not in dims
    assert "± 0" not in md
    assert (paths["figures"] / "sigma_per_dimension.png").stat().st_size > 1000

    # A dataset written before the paper's estimator: its Σ recorded under the old name "union"
    meta_path = tmp_path / "exp" / "reach_dipa_seed-0" / "meta" / "dipa.json"
    meta = json.loads(meta_path.read_text())
    for entry in meta["sigma_history"]:
        if entry["provenance"]["source"] == "estimate":
            entry["provenance"] = {k: v for k, v in entry["provenance"].items()
                                   if k not in ("targets", "timing_slip_part", "timing_slip_steps", "estimator")}
            entry["provenance"]["mask"] = "union"
    meta_path.write_text(json.dumps(meta))
    md = write_report(tmp_path / "exp")["markdown"].read_text()
    assert "| dipa (union-recorded) |" in md and "old mask names" in md
    assert "## Last estimated Σ per action dimension" not in md  # nothing recorded per dimension then
    info = CliRunner().invoke(cli, ["dataset", "info", "--dataset", str(meta_path.parent.parent)])
    assert info.exit_code == 0 and "union-recorded" in info.stdout


def test_run_resumes_after_a_kill_with_the_same_results(tmp_path):
    args = ["run", "--task", "reach", "--methods", "dipa", "--iterations", "2", "--episodes", "2", "--runs", "1",
            "--test-episodes", "2", "--epochs", "5", "--patience", "5", "--workers", "1"]
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    # the workers inherit stderr: communicate() returns once every process of the run has exited,
    # so that none still holds a dataset's writer lock when the run resumes
    proc = subprocess.Popen([sys.executable, "-m", "dipa_cli", *args, "--out", str(tmp_path / "killed")],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    marker = tmp_path / "killed" / "reach_dipa_seed-0" / "dipa" / "policies" / "iter-001"
    deadline = time.time() + 120
    while not (marker / "current.json").exists() and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=120)
    result = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "killed")])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "clean")])
    assert result.exit_code == 0, result.output
    for name in ("iter-001", "iter-002"):
        a = json.loads((tmp_path / "killed/reach_dipa_seed-0/dipa/evaluations" / name / "metrics.json").read_text())
        b = json.loads((tmp_path / "clean/reach_dipa_seed-0/dipa/evaluations" / name / "metrics.json").read_text())
        assert a["per_episode"] == b["per_episode"]
    sigma = [json.loads((tmp_path / d / "reach_dipa_seed-0/meta/dipa.json").read_text())["sigma_history"][-1]["sigma"]
             for d in ("killed", "clean")]
    assert sigma[0] == sigma[1]


def test_grids_sharing_a_run_run_it_once_with_both_decodings(tmp_path):
    from dipa_cli.errors import DipaError
    from dipa_cli.loop.run import plan_runs

    base = dict(task="reach", out=tmp_path, iterations=2, episodes=2, seeds=1, test_episodes=2, train=TINY_TRAIN)
    short_and_long = RunConfig(methods=["dipa", "bc"], task_grid={"max_steps": [20, 40]}, **base)
    free_too = RunConfig(methods=["dipa"], task_grid={"max_steps": [40]}, decodings=["free"], **base)
    plan = plan_runs([short_and_long, free_too])
    assert len(plan) == 4
    assert [run.task_options["max_steps"] for run, _ in plan] == [40, 40, 20, 20]  # longest first
    decodings = {run.name: config.decodings for run, config in plan}
    assert decodings["reach_dipa_max_steps-40_seed-0"] == ["constrained", "free"]
    assert decodings["reach_dipa_max_steps-20_seed-0"] == ["constrained"]
    other_episodes = RunConfig(methods=["dipa"], task_grid={"max_steps": [40]}, **{**base, "episodes": 3})
    with pytest.raises(DipaError, match="two grids with different settings"):
        plan_runs([short_and_long, other_episodes])


def test_the_last_iteration_can_be_tested_on_more_episodes(tmp_path):
    config = small_run(tmp_path / "exp", final_test_episodes=5)
    run_experiment(config)
    root = tmp_path / "exp" / config.runs()[0].name
    counts = {k: json.loads((root / f"dipa/evaluations/iter-00{k}/metrics.json").read_text())["episodes"]
              for k in (1, 2)}
    assert counts == {1: 2, 2: 5}


def run_results(root):
    """What a run produced, less where and how long: its episodes, Σ history, checkpoints and
    evaluations."""
    from dipa_cli.dataset import DipaDataset

    ds = DipaDataset.open(root)
    episodes = [(ep.iteration, ep.state.tolist(), ep.action.tolist(), ep.disturbance.tolist(), ep.mode.tolist())
                for ep in ds.episodes()]
    checkpoints = {(p.parts[-4], p.parts[-2], p.name): p.read_bytes()  # the set's random id aside
                   for p in sorted(root.glob("dipa/policies/iter-*/set-*/seed-*/*"))}
    assert checkpoints
    evaluations = {}
    for path in sorted(root.glob("dipa/evaluations/*/metrics.json")):
        metrics = json.loads(path.read_text())
        metrics["policies"] = [{k: v for k, v in p.items() if k != "path"} for p in metrics["policies"]]
        evaluations[path.parent.name] = {k: v for k, v in metrics.items()
                                         if k not in ("dataset", "seconds", "policy_set")}
    return episodes, [entry["sigma"] for entry in ds.sigma_history], checkpoints, evaluations


def test_a_runs_results_depend_on_neither_worker_count_nor_grouping(tmp_path):
    """The same four runs, once as one grid on one worker, each cell's two seeds going through
    their steps together and trained as one stack, and once as three grids (so planned and
    finished in another order) on two workers, each run alone: every run ends with the same
    data, Σ, checkpoints and evaluations."""
    # minibatches of 8 rows: the stack takes both its batched products and short last minibatches
    base = dict(task="reach", iterations=2, episodes=2, test_episodes=2, train={**TINY_TRAIN, "batch_size": 8})
    one = RunConfig(methods=["dipa", "bc"], seeds=2, out=tmp_path / "one", workers=1, **base)
    assert run_experiment(one)["groups"] == 2
    grids = [RunConfig(methods=["bc"], seeds=2, out=tmp_path / "three", workers=2, stack=1, **base),
             RunConfig(methods=["dipa"], seeds=1, first_seed=1, out=tmp_path / "three", workers=2, stack=1, **base),
             RunConfig(methods=["dipa"], seeds=1, out=tmp_path / "three", workers=2, stack=1, **base)]
    summary = run_experiment(grids)
    assert summary["workers"] == 2 and summary["runs"] == 4 and summary["groups"] == 4
    names = sorted(run.name for run in one.runs())
    assert names == sorted(p.name for p in (tmp_path / "three").iterdir() if p.is_dir())
    for name in names:
        assert run_results(tmp_path / "one" / name) == run_results(tmp_path / "three" / name), name


def test_a_failing_run_of_a_group_stops_alone(tmp_path, monkeypatch):
    """A group's joint training that fails is retried run by run; a run whose step fails is left
    out of the group's later steps and the other goes on to the end, with the results it has
    alone; run again, the failed run resumes and completes."""
    import dipa_cli.loop.run as run_module

    base = dict(task="reach", methods=["dipa"], iterations=2, episodes=2, test_episodes=2, train=TINY_TRAIN)
    alone = RunConfig(seeds=2, out=tmp_path / "alone", workers=1, stack=1, **base)
    run_experiment(alone)
    config = RunConfig(seeds=2, out=tmp_path / "group", workers=1, **base)
    plan = run_module.plan_runs([config])
    real_step = run_module.run_step

    def joint_training_fails(due, out, k):
        raise DipaError("joint training failed")

    def second_run_cannot_evaluate(run, config, root, k, step):
        if run.seed == 1 and step == "evaluate":
            raise DipaError("no display")
        real_step(run, config, root, k, step)

    monkeypatch.setattr(run_module, "train_together", joint_training_fails)
    monkeypatch.setattr(run_module, "run_step", second_run_cannot_evaluate)
    (tmp_path / "group").mkdir()
    seconds, failures = run_module.execute_group(plan, tmp_path / "group", lambda message: None)
    assert [(name, str(err)) for name, err in failures] == [(plan[1][0].name, "no display")]
    first, second = (run.name for run, _ in plan)
    assert len(run_steps_done(tmp_path / "group" / first, plan[0][0], config)) == 2 * 4
    assert run_steps_done(tmp_path / "group" / second, plan[1][0], config) == [(1, "collect"), (1, "train"),
                                                                              (1, "disturbance")]
    monkeypatch.setattr(run_module, "run_step", real_step)
    assert run_module.execute_group(plan, tmp_path / "group", lambda message: None)[1] == []
    for name in (first, second):
        assert run_results(tmp_path / "alone" / name) == run_results(tmp_path / "group" / name), name


def test_runs_are_grouped_by_cell_in_groups_of_near_equal_size(tmp_path):
    from dipa_cli.loop.run import plan_groups, plan_runs

    config = RunConfig(task="reach", methods=["dipa", "bc"], seeds=7, out=tmp_path, iterations=1, episodes=2)
    other = RunConfig(task="reach", methods=["dipa"], seeds=2, first_seed=7, out=tmp_path, iterations=1, episodes=3)
    plan = plan_runs([config, other])

    def cells(groups):
        return [(group[0][0].method, group[0][1].episodes, [run.seed for run, _ in group]) for group in groups]

    assert cells(plan_groups(plan, stack=10, workers=2)) == [
        ("dipa", 2, list(range(7))), ("bc", 2, list(range(7))), ("dipa", 3, [7, 8])]
    assert cells(plan_groups(plan, stack=3, workers=2)) == [
        ("dipa", 2, [0, 1]), ("dipa", 2, [2, 3, 4]), ("dipa", 2, [5, 6]), ("bc", 2, [0, 1]), ("bc", 2, [2, 3, 4]),
        ("bc", 2, [5, 6]), ("dipa", 3, [7, 8])]
    assert sorted(len(g) for g in plan_groups(plan[:7], stack=10, workers=2)) == [3, 4]  # a group per worker
    assert all(len(g) == 1 for g in plan_groups(plan, stack=1, workers=2))


def test_a_grid_resumed_under_another_name_of_its_folder_is_recorded_once(tmp_path, monkeypatch):
    from pathlib import Path

    monkeypatch.chdir(tmp_path)
    grid = dict(task="reach", methods=["dipa"], iterations=1, episodes=1, seeds=1, test_episodes=1, train=TINY_TRAIN)
    for out in (Path("exp"), tmp_path / "exp", Path("exp/../exp")):
        record_experiment(RunConfig(out=out, **grid))
    assert [i["out"] for i in read_experiment(tmp_path / "exp")["invocations"]] == ["exp"]
    record_experiment(RunConfig(out=tmp_path / "exp", **{**grid, "seeds": 2}))  # another grid: recorded
    assert len(read_experiment(tmp_path / "exp")["invocations"]) == 2


def test_resuming_with_other_settings_is_refused_and_extending_is_not(tmp_path):
    out = tmp_path / "exp"
    base = dict(task="reach", methods=["dipa", "bc"], out=out, iterations=2, episodes=2, seeds=1, test_episodes=2,
                train=TINY_TRAIN, workers=2)
    run_experiment(RunConfig(**base))
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    for change in ({"episodes": 3}, {"test_episodes": 3}, {"train": {**TINY_TRAIN, "epochs": 3}}):
        with pytest.raises(DipaError, match=f"was run with {next(iter(change))} = .*choose another --out"):
            run_experiment(RunConfig(**{**base, **change}))
        assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    summary = run_experiment(RunConfig(**{**base, "iterations": 3, "seeds": 2}))  # extends: only new work
    # iterations 1 and 2 of both runs, and bc's iteration-3 Σ step, which has nothing to do
    assert summary["runs"] == 4 and summary["steps_done_before"] == 2 * 2 * 4 + 1


def test_the_run_grid_takes_the_no_pa_operator_style(tmp_path):
    """``dipa run --option operator_style=...``: a grid axis, in every run's name; a PA method
    accepts it (it does not apply there); a style that does not exist is refused up front."""
    grid = {"n_objects": [1], "operator_style": ["manual", "pa_segments"]}
    config = RunConfig(task="pick_place", methods=["bc", "dipa"], out=tmp_path, task_grid=grid, seeds=1)
    names = sorted(run.name for run in config.runs())
    assert names == [f"pick_place_{m}_n_objects-1_operator_style-{s}_seed-0"
                     for m in ("bc", "dipa") for s in ("manual", "pa_segments")]
    with pytest.raises(DipaError, match="operator_style must be one of manual, pa_segments"):
        RunConfig(task="pick_place", methods=["bc"], out=tmp_path, task_grid={"operator_style": ["robot"]})


def test_a_runs_seed_is_read_from_its_evaluations_not_its_folder_name(tmp_path):
    """The report pairs runs by seed: the training seed its evaluations record, whatever the
    folder is called; a dataset whose evaluations name several seeds is no one seed's run."""
    from dipa_cli.report.results import load_runs

    root = tmp_path / "renamed_seed-9"
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=3, seed=4))
    train_iteration(TrainIterationConfig(dataset=root, iteration=1, seeds=1, first_seed=4, train=TINY_TRAIN))
    evaluate(EvaluateConfig(dataset=root, iteration=1, episodes=2, seed=4, workers=1))
    assert load_runs(root)[0].seed == 4
    train_iteration(TrainIterationConfig(dataset=root, iteration=1, seeds=2, first_seed=4, train=TINY_TRAIN))
    evaluate(EvaluateConfig(dataset=root, iteration=1, episodes=2, seed=4, workers=1, name="both"))
    assert load_runs(root)[0].seed is None


def test_a_cell_whose_every_test_episode_failed_is_said_how_they_ended(tmp_path):
    from dipa_cli.report.results import load_results

    out = tmp_path / "exp"
    # three steps: too few to reach the button, so every test episode runs to the step limit
    run_experiment(RunConfig(task="reach", methods=["dipa", "bc"], out=out, iterations=1, episodes=2, seeds=1,
                             test_episodes=3, task_grid={"max_steps": [3]}, train=TINY_TRAIN, workers=1))
    result = CliRunner().invoke(cli, ["report", "--experiment", str(out)])
    assert result.exit_code == 0, result.output
    runs, _ = load_results(out)
    joined: list[str] = []  # the notes come wrapped to the terminal, continuation lines indented
    for line in result.stdout.splitlines():
        if line.startswith("  ") and joined:
            joined[-1] += " " + line.strip()
        else:
            joined.append(line)
    notes = [line for line in joined if " at 0 %: " in line]
    assert len(notes) == 2
    for run, note in zip(sorted(runs, key=lambda r: r.method != "dipa"), notes):
        _, metrics = run.final_evaluation()
        steps = {e["steps"] for e in metrics["per_episode"]}
        assert steps == {3} and not any(e["success"] or e["stalled"] for e in metrics["per_episode"])
        assert note.startswith(f"{run.method} ({run.variant_title()}) at 0 %: all {metrics['episodes']} test "
                               f"episodes of iteration 1 failed: {metrics['episodes']} ran to the step limit "
                               f"(3 steps) without standing still for {metrics['stall_steps']} steps")
        modes = run.failed_final_modes()
        if run.method == "dipa":  # a method with modes: in which they ended
            ended = ", ".join(f"{mode} {n}" for mode, n in sorted(modes.items(), key=lambda kv: -kv[1]))
            assert note.endswith(f"; they ended in mode {ended}, "
                                 f"{metrics['failed_with_wrong_switch'] or 'none'} after a wrong mode switch.")
        else:
            assert note.endswith("steps.")
    assert all(note in (out / "report" / "report.md").read_text() for note in notes)
