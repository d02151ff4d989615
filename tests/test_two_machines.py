"""The loop across two machines: collect on A, copy, train and update Σ on B, copy back,
collect the next iteration on A; every copy checked against the manifest."""

import hashlib
import json
import shutil

import numpy as np
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.stderr
    return result.stdout


def test_collect_on_a_train_on_b_continue_on_a(tmp_path):
    robot, trainer = tmp_path / "robot-pc" / "reach", tmp_path / "gpu-box" / "reach"
    run("collect", "--task", "reach", "--iter", 1, "--episodes", 6, "--dataset", robot)

    shutil.copytree(robot, trainer)
    assert "files match the manifest" in run("dataset", "verify", "--dataset", trainer)
    run("train", "--dataset", trainer, "--iter", 1, "--seeds", 1, "--epochs", 3, "--device", "cpu")
    run("update-disturbance", "--dataset", trainer, "--iter", 1)
    out = run("dataset", "verify", "--dataset", trainer)
    assert "files match the manifest" in out and "unlisted" not in out  # checkpoints are covered

    shutil.copytree(trainer, robot, dirs_exist_ok=True)
    run("dataset", "verify", "--dataset", robot)
    sigma = DipaDataset.open(robot).sigma(2)
    assert sigma is not None and np.all(sigma > 0)
    run("collect", "--task", "reach", "--iter", 2, "--episodes", 3, "--dataset", robot)
    run("dataset", "verify", "--dataset", robot)
    assert validate(robot) == []

    ds = DipaDataset.open(robot)
    assert ds.iterations == [1, 2] and ds.num_episodes == 9
    second = ds.episodes([2])
    manual = np.concatenate([e.mode for e in second]) == 0
    assert np.all(np.abs(np.concatenate([e.disturbance for e in second])[manual]).sum(axis=1) > 0)
    provenance = ds.sigma_history[1]["provenance"]
    current = json.loads((robot / "dipa/policies/iter-001/current.json").read_text())
    assert provenance["policy_set"] == current["set"]
    assert provenance["policies"] == [{"path": f"dipa/policies/iter-001/{current['set']}/seed-0",
                                       "sha256": current["seeds"][0]["sha256"], "seed": 0}]
    assert hashlib.sha256((robot / provenance["policies"][0]["path"] / "system.json").read_bytes()
                          ).hexdigest() == current["seeds"][0]["sha256"]
