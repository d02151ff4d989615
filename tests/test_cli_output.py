"""What the commands print names its numbers: Σ per action dimension with units and σ,
switches by mode name, losses by name, the epoch limit when it ended training, each task's
options, modes and cycle, and the summary table at the end of a run and of a report."""

import math
import re

import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.report.document import SUMMARY_HEADER, zero_success_notes
from dipa_cli.report.results import load_results
from dipa_cli.tasks.registry import load_task


def dipa(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, (args, result.output, result.stderr)
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    ds = tmp_path_factory.mktemp("out") / "ds"
    dipa("collect", "--task", "reach", "--iter", 1, "--episodes", 4, "--dataset", ds)
    return ds, dipa("train", "--dataset", ds, "--iter", 1, "--seeds", 1, "--epochs", 2, "--patience", 50,
                    "--device", "cpu")


def test_train_names_its_losses_and_says_the_epoch_limit_ended_it(trained):
    _, result = trained
    assert "action [MSE of the normalised action" in result.stdout
    assert "mode [cross-entropy (nats)]" in result.stdout
    assert result.stdout.count("ran all 2 epochs") == 2
    assert "warning: the --epochs 2 limit, not early stopping, ended training of seed 0 action, seed 0 mode" \
        in result.stderr


def test_early_stopping_is_not_taken_for_the_limit(tmp_path):
    ds = tmp_path / "ds"
    dipa("collect", "--task", "reach", "--iter", 1, "--episodes", 4, "--dataset", ds)
    result = dipa("train", "--dataset", ds, "--iter", 1, "--seeds", 1, "--epochs", 300, "--patience", 1,
                  "--device", "cpu")
    stopped = re.findall(r"early stopping ended it after (\d+)", result.stdout)
    assert len(stopped) == 2 and all(int(n) < 300 for n in stopped)
    assert "warning" not in result.stderr


def test_update_disturbance_prints_sigma_per_named_dimension_with_units(trained):
    ds, _ = trained
    out = dipa("update-disturbance", "--dataset", ds, "--iter", 1).stdout
    task = load_task("reach")
    rows = {line.split()[0]: line.split() for line in out.splitlines()
            if line.split() and line.split()[0] in task.action_names}
    assert set(rows) == set(task.action_names)
    for name, unit in zip(task.action_names, task.action_units):
        cells = rows[name]
        variance, sigma = float(cells[1]), float(cells[3])
        assert cells[2] == f"{unit}²" and cells[4] == unit
        assert math.isclose(sigma, math.sqrt(variance), rel_tol=0.01, abs_tol=1e-3)


def test_evaluate_counts_its_episodes_and_names_the_modes(trained):
    ds, _ = trained
    result = dipa("evaluate", "--dataset", ds, "--iter", 1, "--test-episodes", 3, "--workers", 1)
    assert "/3 " in result.stderr and "3/3" in result.stderr  # the bar has a total: 3 episodes × 1 seed
    names = {m.name for m in load_task("reach").modes}
    switches = re.findall(r"\((\w+) → (\w+) ×\d+", result.stdout)
    assert all(a in names and b in names for a, b in switches)
    assert "mode switches per episode" in result.stdout


def test_tasks_show_options_with_defaults_modes_and_cycle():
    out = dipa("tasks").stdout
    assert "n_objects=1" in out and "threshold='xl'" in out
    task = load_task("pick_place")
    cycle = " → ".join(task.modes[m].name + ("*" if task.modes[m].manual else "") for m in task.cycle)
    assert cycle in out
    assert "delta.theta [rad]" in out


def test_operators_show_their_options_with_defaults():
    out = dipa("operators").stdout
    assert re.search(r"^replay: .*\n  options  dataset, episode=0", out, re.M)


def test_run_and_report_end_with_the_summary_table(tmp_path):
    study = tmp_path / "study"
    out = dipa("run", "--task", "reach", "--methods", "bc", "--iterations", 1, "--episodes", 2, "--runs", 1,
               "--test-episodes", 1, "--epochs", 2, "--workers", 1, "--out", study).stdout
    table = out.splitlines()[1:]
    assert table[0].split("  ")[0] == SUMMARY_HEADER[0] and SUMMARY_HEADER[3] in table[0], out
    # then a sentence on each cell whose every test episode failed, if any
    notes = zero_success_notes(load_results(study)[0])
    assert table[2].startswith("bc ") and max(map(len, table)) <= 100
    # each note wrapped to the terminal's 100 columns, its continuation lines indented
    assert " ".join(line.strip() for line in table[3:]) == " ".join(notes)
    report = dipa("report", "--experiment", study).stdout
    assert report.splitlines()[2:] == table
