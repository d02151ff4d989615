"""A plugin package is a full citizen: its task, the scripted controller of that task, its
operators and its task's judge work through entry points alone, like dipa's own backends."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate
from dipa_cli.operators import OperatorConfigError, load_operator
from dipa_cli.tasks import load_task

ENTRY_POINTS = {"dipa.tasks": {"zz_line": "zz_line_plugin:LineTask"},
                "dipa.controllers": {"zz_line": "zz_line_plugin:LineController"},
                "dipa.operators": {"zz-stubborn": "zz_line_plugin:StubbornOperator",
                                   "zz-steady": "zz_line_plugin:SteadyOperator"}}


def dipa(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture
def line_plugin(install_plugin):
    install_plugin("zz_line_plugin", ENTRY_POINTS)


def test_the_plugin_is_listed_and_loaded(line_plugin):
    assert "zz_line" in dipa("tasks")
    assert "zz-steady" in dipa("operators")
    task = load_task("zz_line")
    assert type(load_operator("scripted", task)._controller).__name__ == "LineController"


def test_without_the_plugin_its_task_has_no_scripted_operator(install_plugin):
    install_plugin("zz_line_plugin", {"dipa.tasks": ENTRY_POINTS["dipa.tasks"]})
    with pytest.raises(OperatorConfigError, match="no scripted operator for task 'zz_line'"):
        load_operator("scripted", load_task("zz_line"))


def test_a_plugin_task_runs_the_loop_with_its_controller_operators_and_judge(line_plugin, tmp_path):
    root = tmp_path / "line"
    dipa("collect", "--task", "zz_line", "--iter", 1, "--episodes", 4, "--dataset", root)
    dipa("collect", "--task", "zz_line", "--iter", 1, "--episodes", 2, "--dataset", root, "--operator", "zz-steady")
    assert validate(root) == []  # the schema takes the plugin's operator kind
    ds = DipaDataset.open(root)
    assert [e["operator"]["kind"] for e in ds.episodes_meta] == ["scripted"] * 4 + ["zz-steady"] * 2
    assert all(e["success"] for e in ds.episodes_meta)
    # the scripted controller switched within 0.3 of the goal, the plugin's own operator past it
    for ep in ds.iter_episodes():
        switch = int(np.flatnonzero(ep.mode)[0])
        gap = ep.state[switch, 1] - ep.state[switch, 0]
        assert (abs(gap) < 0.3) if ep.operator_kind == "scripted" else (gap <= 0)

    dipa("train", "--dataset", root, "--iter", 1, "--seeds", 1, "--epochs", 5, "--patience", 5)
    out = dipa("update-disturbance", "--dataset", root, "--iter", 1)
    assert "asked of the operator" in out
    estimator = DipaDataset.open(root).sigma_history[-1]["provenance"]["estimator"]
    assert {o["kind"]: o["status"] for o in estimator["operators"]} == {"scripted": "answers", "zz-steady": "answers"}

    dipa("evaluate", "--dataset", root, "--iter", 1, "--test-episodes", 3, "--workers", 1)
    metrics = json.loads((root / "dipa/evaluations/iter-001/metrics.json").read_text())
    # the task's judge, the plugin's operator that never switches, calls every switch wrong
    switched = [r for r in metrics["per_episode"] if r["mode_switches"]]
    assert switched
    assert all(r["first_wrong_switch"]["from"] == 0 for r in switched)
    assert metrics["episodes_with_wrong_switch"] == len(switched)


def test_the_schema_takes_every_plain_operator_kind_and_only_those():
    from pathlib import Path

    import jsonschema

    from dipa_cli.dataset.episode import OPERATOR_KIND

    schema = json.loads((Path(__file__).parents[1] / "dipa_cli/dataset/dipa-dataset.schema.json").read_text())
    kind = schema["properties"]["episodes"]["items"]["properties"]["operator"]["properties"]["kind"]
    assert kind["pattern"] == f"^{OPERATOR_KIND.pattern}$"  # the schema and the code say the same
    for name in ("scripted", "lerobot-teleop", "zz_line2"):
        jsonschema.validate(name, kind)
    for name in ("", "Scripted", "a b", "-x", "x" * 65, "../x"):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(name, kind)


def test_an_operator_whose_kind_is_not_a_plain_name_is_refused(install_plugin):
    install_plugin("zz_line_plugin",
                   {**ENTRY_POINTS, "dipa.operators": {"shouting": "zz_line_plugin:ShoutingOperator"}})
    with pytest.raises(OperatorConfigError, match="has kind 'STEADY!'; a kind is a plain name"):
        load_operator("shouting", load_task("zz_line"))
