"""``dipa run --dry-run``: the grid, its steps and their expected time, from the study's own step
records where it has any, else from the stated defaults; nothing written."""

import json
import re

from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.loop.estimate import DEFAULT_SECONDS_PER_FRAME, estimate_study
from dipa_cli.loop.run import RunConfig
from dipa_cli.tasks.registry import load_task

STUDY = ["run", "--task", "reach", "--methods", "dipa,bc", "--episodes", "2", "--runs", "1", "--test-episodes", "2",
         "--epochs", "5", "--patience", "5", "--workers", "1"]


def test_a_dry_run_of_a_new_study_prints_its_grid_and_default_times_and_writes_nothing(tmp_path):
    out = tmp_path / "study"
    result = CliRunner().invoke(cli, [*STUDY, "--iterations", "3", "--out", str(out), "--dry-run"])
    assert result.exit_code == 0, result.output
    assert not out.exists()
    assert "dry run: nothing written" in result.stdout
    rows = [line.split() for line in result.stdout.splitlines() if line.split()[:1] in (["dipa"], ["bc"])]
    assert [row[0] for row in rows] == ["dipa", "bc"] and all("defaults" in row for row in rows)
    assert "24 steps, 24 to do (6 collect, 6 train, 6 disturbance, 6 evaluate)" in result.stdout
    config = RunConfig(task="reach", methods=["dipa", "bc"], out=out, iterations=3, episodes=2, seeds=1,
                       test_episodes=2, train={"epochs": 5, "patience": 5}, workers=1)
    limit = load_task("reach").max_steps
    frames = {"collect": 3 * 2 * limit, "evaluate": 3 * 2 * limit, "train": 6 * 2 * limit, "disturbance": 6 * 2 * limit}
    expected = sum(DEFAULT_SECONDS_PER_FRAME[s] * n for s, n in frames.items()) * 2 \
        - DEFAULT_SECONDS_PER_FRAME["disturbance"] * frames["disturbance"]  # bc estimates no Σ
    assert abs(estimate_study(config).worker_seconds - expected) < 1e-9


def test_a_dry_run_of_a_started_study_counts_what_is_left_at_its_own_step_times(tmp_path):
    out = tmp_path / "study"
    assert CliRunner().invoke(cli, [*STUDY, "--iterations", "1", "--out", str(out)]).exit_code == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    result = CliRunner().invoke(cli, [*STUDY, "--iterations", "3", "--out", str(out), "--dry-run"])
    assert result.exit_code == 0, result.output
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert "24 steps, 14 to do (4 collect, 4 train, 2 disturbance, 4 evaluate)" in result.stdout
    assert result.stdout.count("this study's records") == 2
    dipa = json.loads((out / "reach_dipa_seed-0" / "dipa" / "timing.json").read_text())
    bc = json.loads((out / "reach_bc_seed-0" / "dipa" / "timing.json").read_text())
    config = RunConfig(task="reach", methods=["dipa", "bc"], out=out, iterations=3, episodes=2, seeds=1,
                       test_episodes=2, train={"epochs": 5, "patience": 5}, workers=1)
    # one of each step done per run: each left step costs what its one record took (bc has no Σ step)
    expected = 2 * sum(dipa.values()) + 2 * (bc["collect"] + bc["train"] + bc["evaluate"])
    assert abs(estimate_study(config).worker_seconds - expected) < 1e-6
    assert re.search(r"about \d+ s on 1 worker", result.stdout)
