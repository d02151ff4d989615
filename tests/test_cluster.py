"""``dipa run --cluster``: a study's steps as Ray tasks on a real two-node local cluster, compared
with the local runner; a node removed mid-study; what a node sends back, checked."""

import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset.verify import verify
from dipa_cli.errors import DipaError
from dipa_cli.loop.run import RunConfig, execute_run, run_experiment
from test_evaluate_run_report import TINY_TRAIN, run_results

STUDY = dict(task="reach", methods=["dipa"], iterations=2, episodes=2, seeds=2, test_episodes=2, train=TINY_TRAIN)


def test_without_a_cluster_nothing_imports_ray():
    code = ("import sys; import dipa_cli.cli.run_cmd, dipa_cli.loop.run, dipa_cli.loop.cluster; "
            "sys.exit('ray' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


@pytest.mark.parametrize("args, message", [
    (["--cluster", "spark://head:7077"], "--cluster takes ray or ray://HOST:PORT"),
    (["--shared-fs"], "a shared filesystem is a cluster's"),
])
def test_a_bad_cluster_option_is_one_line(tmp_path, args, message):
    result = CliRunner().invoke(cli, ["run", "--task", "reach", "--methods", "bc", "--out", str(tmp_path / "x"),
                                      *args])
    assert result.exit_code == 2 and message in result.stderr and "Traceback" not in result.output
    assert not (tmp_path / "x").exists()


def test_no_reachable_cluster_is_one_line(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")  # nothing listens there
    result = CliRunner().invoke(cli, ["run", "--task", "reach", "--methods", "bc", "--out", str(tmp_path / "x"),
                                      "--cluster", "ray"])
    assert result.exit_code == 2 and "no Ray cluster reached" in result.stderr


# What a node sends back ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def run_and_config():
    config = RunConfig(out="unused", **STUDY)
    return config.runs()[0], config


def result(files, deleted=()):
    return {"node": "n:abc", "seconds": 0.1, "files": list(files), "deleted": list(deleted)}


REFUSED = r"nothing (of it )?was (landed|applied)"


@pytest.mark.parametrize("step, files", [
    ("collect", ["dipa/policies/iter-001/current.json"]),  # not what a collection writes
    ("collect", ["meta/info.json", "meta/notes.txt"]),      # not a dataset file: the commit refuses it
    ("train", ["dipa/policies/iter-002/set-0123456789abcdef/seed-0/system.json"]),  # another iteration
    ("train", ["dipa/policies/iter-001/set-0123456789abcdef/seed-7/system.json"]),  # another seed
    ("train", ["dipa/policies/iter-001/current.json"]),     # no checkpoint at all
    ("evaluate", ["dipa/evaluations/iter-002/metrics.json"]),
    ("evaluate", ["dipa/timing.json"]),
])
def test_a_file_the_step_does_not_write_is_refused_and_nothing_lands(tmp_path, run_and_config, step, files):
    from dipa_cli.loop.cluster import land_step

    run, config = run_and_config
    root = tmp_path / "run"
    with pytest.raises(DipaError, match=REFUSED):
        land_step(root, run, config, 1, step, result([(rel, b"{}") for rel in files]), sent_files=set())
    assert not root.exists() and list(tmp_path.iterdir()) == []


def test_a_first_collection_that_makes_no_dataset_leaves_no_folder(tmp_path, run_and_config):
    from dipa_cli.loop.cluster import land_step

    run, config = run_and_config
    files = [("meta/info.json", b'{"codebase_version": "v2.1"}'), ("meta/dipa.json", b"{}")]
    with pytest.raises(DipaError, match="LeRobot v2.1 dataset"):
        land_step(tmp_path / "run", run, config, 1, "collect", result(files), sent_files=set())
    assert list(tmp_path.iterdir()) == []


def test_a_deletion_the_step_does_not_make_is_refused(tmp_path, run_and_config):
    from dipa_cli.loop.cluster import land_step

    run, config = run_and_config
    for rel in ("meta/info.json", "data/chunk-000/file-000.parquet"):  # not a data file; not sent
        with pytest.raises(DipaError, match=REFUSED):
            land_step(tmp_path, run, config, 1, "collect", result([], deleted=[rel]),
                      sent_files={"meta/info.json"})


@pytest.mark.parametrize("rel", ["../outside.json", "/etc/passwd", "meta/./info.json", "data//x", "a\\b"])
def test_a_path_outside_the_run_folder_is_refused(rel):
    from dipa_cli.loop.cluster import _check_result

    with pytest.raises(DipaError, match="not a path inside"):
        _check_result(result([(rel, b"x")]), shared=False)
    with pytest.raises(DipaError, match="not a path inside"):
        _check_result(result([], deleted=[rel]), shared=False)


@pytest.mark.parametrize("bad", [None, "text", {"node": "n", "seconds": 1.0}, {**result([]), "files": [("a", "str")]},
                                 {**result([]), "seconds": float("nan")}, {**result([]), "extra": 1}])
def test_a_malformed_result_is_refused(bad):
    from dipa_cli.loop.cluster import _check_result

    with pytest.raises(DipaError, match="nothing of it was landed"):
        _check_result(bad, shared=False)


def test_a_result_over_the_size_bound_is_refused(monkeypatch):
    from dipa_cli import limits
    from dipa_cli.loop.cluster import _check_result

    monkeypatch.setattr(limits, "MAX_STEP_BYTES", 10)
    with pytest.raises(DipaError, match="more than 10 bytes"):
        _check_result(result([("meta/info.json", b"x" * 11)]), shared=False)


# A real two-node cluster ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def cluster():
    """A head and a second node of 1 CPU each, small object stores, no dashboard, named by
    RAY_ADDRESS as `--cluster ray` reads it. This process connects once, so the studies of the
    tests share one Ray job and its worker processes (each job starts its own, importing
    torch and MuJoCo anew); the killed-driver test's CLI connects on its own."""
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": 80 << 20,
                                                          "include_dashboard": False})
    nodes.add_node(num_cpus=1, object_store_memory=80 << 20)
    nodes.wait_for_nodes()
    before = os.environ.get("RAY_ADDRESS")
    os.environ["RAY_ADDRESS"] = nodes.address
    ray.init(address=nodes.address, log_to_driver=False, logging_level="warning")
    yield nodes
    ray.shutdown()
    if before is None:
        os.environ.pop("RAY_ADDRESS")
    else:
        os.environ["RAY_ADDRESS"] = before
    nodes.shutdown()


def two_nodes(cluster):
    """The second node (added again if a test removed it)."""
    workers = list(cluster.worker_nodes)
    if workers:
        return workers[0]
    node = cluster.add_node(num_cpus=1, object_store_memory=80 << 20)
    cluster.wait_for_nodes()
    return node


@pytest.fixture(scope="module")
def local_results(tmp_path_factory):
    """The study's runs as the local runner does them: each run's steps by ``execute_run``, the
    function every local worker runs."""
    out = tmp_path_factory.mktemp("local")
    config = RunConfig(out=out, **STUDY)
    for run in config.runs():
        execute_run(run, config, out / run.name, lambda message: None)
    return {run.name: run_results(out / run.name) for run in config.runs()}


def assert_same_as_local(out, local_results):
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(local_results)
    for name, expected in local_results.items():
        assert run_results(out / name) == expected, name
        report = verify(out / name)
        assert report.problems == [], report.problems


@pytest.mark.slow
def test_a_study_on_two_nodes_equals_the_local_runner(tmp_path, cluster, local_results):
    second = two_nodes(cluster)
    messages = []
    summary = run_experiment(RunConfig(out=tmp_path / "exp", cluster="ray", **STUDY),
                             progress=lambda message, done, total: messages.append(message))
    assert_same_as_local(tmp_path / "exp", local_results)
    assert summary["steps_run"] == {"collect": 4, "train": 4, "disturbance": 4, "evaluate": 4}
    assert len(summary["nodes"]) == 2 and sum(summary["nodes"].values()) == 16  # both nodes worked
    assert any(label.endswith(second.node_id[:6]) for label in summary["nodes"])
    assert summary["bytes_sent"]["train"] > 0 and summary["bytes_returned"]["collect"] > 0
    assert all(" · " in m for m in messages[1:])  # per-node counts on every step's line
    again = run_experiment(RunConfig(out=tmp_path / "exp", cluster="ray", **STUDY))
    assert again["steps_done_before"] == again["steps_total"] and sum(again["steps_run"].values()) == 0

    shared = run_experiment(RunConfig(out=tmp_path / "shared", cluster="ray", shared_filesystem=True, **STUDY))
    assert shared["bytes_sent"] == {step: 0 for step in shared["bytes_sent"]}
    assert_same_as_local(tmp_path / "shared", local_results)


@pytest.mark.slow
def test_a_node_removed_mid_study_costs_only_its_running_steps(tmp_path, cluster, local_results):
    """The head's CPU is held by another task, so every step runs on the second node; that node
    is killed while it runs one (the step's temporary folder seen just before), the head
    is freed, and the lost steps run again there."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    def hold_cpu(seconds):  # defined here: sent by value, importable by no worker
        time.sleep(seconds)

    second = two_nodes(cluster)
    label_end = second.node_id[:6]
    head = ray.get_runtime_context().get_node_id()
    hold = ray.remote(num_cpus=1)(hold_cpu).options(
        scheduling_strategy=NodeAffinitySchedulingStrategy(head, soft=False)).remote(600)
    while ray.available_resources().get("CPU", 0) > 1:
        time.sleep(0.05)
    step_folders = set(Path(tempfile.gettempdir()).glob("dipa-step-*"))
    second_worked = threading.Event()

    def progress(message, done, total):
        if any(part.split(" ")[0].endswith(label_end) for part in message.split(" · ")[-1].split(", ")):
            second_worked.set()

    outcome = {}
    driver = threading.Thread(target=lambda: outcome.update(summary=run_experiment(
        RunConfig(out=tmp_path / "exp", cluster="ray", **STUDY), progress=progress)), daemon=True)
    driver.start()
    assert second_worked.wait(180), "the second node ran no step"
    deadline = time.monotonic() + 120
    # killed while a step's temporary folder exists, so it is running one (polled: the machine may be loaded);
    # the folder may or may not outlive the kill (a worker ended by SIGTERM cleans it up)
    running = set()
    while not running and time.monotonic() < deadline:
        running = set(Path(tempfile.gettempdir()).glob("dipa-step-*")) - step_folders
        time.sleep(0.005)
    cluster.remove_node(second, allow_graceful=False)
    ray.cancel(hold, force=True)
    driver.join(300)
    for folder in set(Path(tempfile.gettempdir()).glob("dipa-step-*")) - step_folders:
        shutil.rmtree(folder, ignore_errors=True)
    assert "summary" in outcome, "the study did not complete"
    assert running, "no step was running on the removed node"
    summary = outcome["summary"]
    assert sum(summary["steps_run"].values()) == 16  # every step landed once
    assert len(summary["nodes"]) == 2  # the head ran the rest
    assert_same_as_local(tmp_path / "exp", local_results)


@pytest.mark.slow
def test_a_step_failing_for_its_own_reason_fails_its_run_once(tmp_path, cluster):
    two_nodes(cluster)
    started = time.perf_counter()
    config = RunConfig(out=tmp_path / "exp", cluster="ray",
                       **{**STUDY, "iterations": 1, "train": {**TINY_TRAIN, "lr": -1.0}})
    with pytest.raises(DipaError, match=r"2 of 2 runs failed .*invalid training configuration: lr must be > 0"):
        run_experiment(config)
    assert time.perf_counter() - started < 120
    for run in config.runs():  # collected, then stopped at its training: nothing more was tried
        assert not (tmp_path / "exp" / run.name / "dipa" / "policies").exists()
        assert verify(tmp_path / "exp" / run.name).problems == []


@pytest.mark.slow
def test_a_killed_driver_resumes_with_the_same_results(tmp_path, cluster, local_results):
    import signal

    two_nodes(cluster)
    out = tmp_path / "exp"
    args = ["run", "--task", "reach", "--methods", "dipa", "--iterations", "2", "--episodes", "2", "--runs", "2",
            "--test-episodes", "2", "--epochs", "5", "--patience", "5", "--cluster", "ray", "--out", str(out)]
    driver = subprocess.Popen([sys.executable, "-m", "dipa_cli", *args], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)  # RAY_ADDRESS: the cluster's
    deadline = time.time() + 180
    while not list(out.glob("*/dipa/policies/iter-001/current.json")) and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(driver.pid, signal.SIGKILL)
    driver.wait()
    assert list(out.glob("*/dipa/policies/iter-001/current.json")), "the driver landed no training"
    summary = run_experiment(RunConfig(out=out, cluster="ray", **STUDY))
    assert 0 < summary["steps_done_before"] < summary["steps_total"]
    assert_same_as_local(out, local_results)
