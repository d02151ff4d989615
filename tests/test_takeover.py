"""Takeover under partial automation: the gate, the recorded intervention, training on the
operator's steps, and the takeover methods through ``dipa run`` and the report."""

import json
import re
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import DatasetSpec, DipaDataset, Episode, layout
from dipa_cli.dataset.validate import validate
from dipa_cli.errors import DatasetError, DipaError
from dipa_cli.methods import HANDBACK_STEPS, METHODS, TAKEOVER_MARGIN, Takeover
from dipa_cli.operators.base import Operator
from dipa_cli.operators.registry import load_operator
from dipa_cli.rollout.collect import CollectConfig, collect
from dipa_cli.rollout.episode import Disturbance
from dipa_cli.rollout.takeover import Gate, check_gate_operator, disagrees, run_takeover_episode
from dipa_cli.tasks.registry import load_task


def dipa(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output + result.stderr
    return result.stdout


# The gate, by hand --------------------------------------------------------------------------

def test_a_wrong_mode_is_a_disagreement_whatever_the_actions():
    same = np.zeros(3)
    assert disagrees(1, same, 0, same, manual=False, margin=0.25)
    assert disagrees(0, same, 1, same, manual=True, margin=10.0)


def test_an_action_within_the_margin_passes_and_one_beyond_it_in_any_dimension_does_not():
    operator = np.array([1.0, -0.5, 0.0])
    assert not disagrees(0, operator + [0.25, -0.25, 0.1], 0, operator, manual=True, margin=0.25)
    assert disagrees(0, operator + [0.0, 0.0, 0.26], 0, operator, manual=True, margin=0.25)
    # a shared automatic mode runs the same automation: only the mode can differ there
    assert not disagrees(1, operator + 5, 1, operator, manual=False, margin=0.25)


def test_the_operator_hands_back_after_k_agreeing_steps_in_a_row():
    gate = Gate(handback_steps=3)
    disagreement = [False, False, True, False, False, True, False, False, False, False, True, False]
    drives = [gate.step(d) for d in disagreement]
    # takeover at step 2; the disagreement at 5 restarts the count; 6, 7, 8 agree, so 9 is the
    # learned system's; the disagreement at 10 is a second takeover
    assert drives == [False, False, True, True, True, True, True, True, True, False, True, True]
    assert gate.takeovers == 2


def test_the_methods_declare_their_takeover():
    assert METHODS["hg-dipa"].takeover == Takeover(TAKEOVER_MARGIN, HANDBACK_STEPS)
    assert not METHODS["hg-dipa"].disturbance
    assert METHODS["hg-dipa-disturbed"].disturbance and METHODS["hg-dipa-disturbed"].sigma_mask == "predicted-manual"
    assert all(METHODS[m].takeover is None for m in ("dipa", "dipa-minus", "s-dipa-minus", "bcpa", "dart", "bc"))
    with pytest.raises(DipaError, match="margin"):
        Takeover(margin=-1.0)
    with pytest.raises(DipaError, match="hand-back"):
        Takeover(handback_steps=0)


# Episodes with stand-in learned systems (no training) -----------------------------------------

class OperatorAsSystem:
    """A learned system that does what the scripted operator would, optionally with its action
    shifted and its mode frozen in the first one."""

    def __init__(self, operator, shift=0.0, frozen=False):
        self.operator, self.shift, self.frozen = operator, shift, frozen

    def decide_mode(self, state, mode, constrained=True):
        return mode if self.frozen else self.operator.next_mode(state, mode)

    def manual_action(self, state, mode):
        return self.operator.manual_action(state, mode) + np.float32(self.shift)


def takeover_episode(system_of, margin=0.25, handback=3, seed=3):
    task = load_task("reach")
    operator = load_operator("scripted", task)
    env = task.make_env()
    try:
        return task, run_takeover_episode(task, env, system_of(operator), operator, Takeover(margin, handback),
                                          seed=seed, disturbance=Disturbance(None, 3),
                                          rng=np.random.default_rng(0), iteration=2)
    finally:
        env.close()


def test_a_system_that_agrees_is_never_taken_over():
    _, ep = takeover_episode(lambda op: OperatorAsSystem(op, shift=0.2))
    assert ep.success and not ep.intervention.any() and ep.takeover["takeovers"] == 0
    np.testing.assert_allclose(ep.action[ep.mode == 0], ep.operator_action[ep.mode == 0] + 0.2, atol=1e-6)


def test_an_action_beyond_the_margin_is_taken_over_at_once():
    _, ep = takeover_episode(lambda op: OperatorAsSystem(op, shift=0.3))
    assert ep.intervention[0] and ep.takeover["takeovers"] >= 1
    np.testing.assert_array_equal(ep.action[ep.intervention], ep.operator_action[ep.intervention])


def test_a_wrong_mode_is_taken_over_where_the_operator_switches():
    task, ep = takeover_episode(lambda op: OperatorAsSystem(op, frozen=True), handback=100)
    switch = int(np.flatnonzero(ep.operator_mode != task.cycle[0])[0])
    assert not ep.intervention[:switch].any() and ep.intervention[switch:].all()
    np.testing.assert_array_equal(ep.mode, ep.operator_mode)  # the operator's mode ran from the switch on
    assert ep.success


def test_an_operator_that_cannot_be_asked_cannot_gate():
    class Person(Operator):
        kind = "human"

        def next_mode(self, state, mode):
            return mode

        def act(self, state, mode):
            return np.zeros(3, np.float32)

    with pytest.raises(DipaError, match="cannot say what it would do by hand"):
        check_gate_operator(Person(load_task("reach")))


# The dataset -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A tiny `dipa run` of hg-dipa and dipa on reach, with its report: hg-dipa's iteration 1
    demonstrated, iteration 2 by takeover."""
    out = tmp_path_factory.mktemp("takeover") / "study"
    dipa("run", "--task", "reach", "--methods", "hg-dipa,dipa", "--iterations", 2, "--episodes", 2, "--runs", 1,
         "--test-episodes", 2, "--epochs", 5, "--patience", 5, "--workers", 2, "--out", out)
    dipa("report", "--experiment", out)
    return out


def hg_dataset(study):
    return next(study.glob("reach_hg-dipa_*"))


@pytest.mark.slow
def test_the_intervention_feature_is_lerobot_s_and_consistent(study):
    root = hg_dataset(study)
    assert validate(root) == []
    features = json.loads((root / layout.INFO).read_text())["features"]
    assert features[layout.INTERVENTION] == {"dtype": "bool", "shape": [1], "names": None}
    assert features[layout.OPERATOR_ACTION]["names"] == ["delta.x", "delta.y", "delta.z"]
    assert layout.INTERVENTION not in json.loads((next(study.glob("reach_dipa_*")) / layout.INFO).read_text())[
        "features"]
    ds = DipaDataset.open(root)
    for ep, entry in zip(ds.episodes(), ds.episodes_meta):
        acted = ep.intervention
        np.testing.assert_array_equal(ep.mode[acted], ep.operator_mode[acted])
        np.testing.assert_array_equal(ep.action[acted], ep.operator_action[acted])
        if ep.iteration == 1:
            assert acted.all() and "takeover" not in entry
        else:
            assert entry["takeover"]["steps"] == int(acted.sum())
            assert entry["takeover"]["manual_steps"] == int((acted & np.isin(ep.mode, ds.manual_modes)).sum())
            assert entry["takeover"]["system"].startswith("dipa/policies/iter-001/")
    info = dipa("dataset", "info", "--dataset", root)
    taken = sum(e["takeover"]["steps"] for e in ds.episodes_meta if e["iteration"] == 2)
    assert "takeover steps" in info and re.search(rf"^\s+2\s+2\s+\d+\s+\d+\s+{taken}\s", info, re.M)


@pytest.mark.slow
def test_the_same_seed_collects_the_same_takeover_episodes(study, tmp_path):
    root = hg_dataset(study)
    again = tmp_path / "again"
    shutil.copytree(root, again)
    first = DipaDataset.open(again)
    second = [e["episode_index"] for e in first.episodes_meta if e["iteration"] == 2]
    dipa("dataset", "drop-episodes", "--dataset", again, "--episode-ids", ",".join(map(str, second)))
    dipa("collect", "--task", "reach", "--iter", 2, "--episodes", 2, "--method", "hg-dipa", "--dataset", again)
    for a, b in zip(DipaDataset.open(root).episodes([2]), DipaDataset.open(again).episodes([2]), strict=True):
        for field in ("state", "action", "mode", "intervention", "operator_mode", "operator_action"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


@pytest.mark.slow
def test_training_uses_the_operator_s_steps_only(tmp_path):
    from dipa_cli.learning.train import TrainConfig, train_system

    task, taken_over = takeover_episode(lambda op: OperatorAsSystem(op, frozen=True), handback=100)
    _, untouched = takeover_episode(lambda op: OperatorAsSystem(op), seed=4)
    assert (~taken_over.intervention).any() and taken_over.intervention.any() and not untouched.intervention.any()
    demonstrated = Episode(state=taken_over.state, action=taken_over.operator_action,
                           disturbance=np.zeros_like(taken_over.action), mode=taken_over.operator_mode, iteration=1)
    episodes = [demonstrated, taken_over, untouched]
    result = train_system(episodes, task, METHODS["hg-dipa"], TrainConfig(epochs=2, val_fraction=0), tmp_path / "s")
    acted = np.concatenate([e.operator_steps for e in episodes])
    manual = np.concatenate([e.mode for e in episodes]) == 0
    assert result.networks["mode"].train_steps == int(acted.sum()) < sum(len(e) for e in episodes)
    assert result.networks["action"].train_steps == int((acted & manual).sum())


@pytest.mark.slow
def test_validate_finds_an_operator_action_that_is_not_what_ran(study, tmp_path):
    root = hg_dataset(study)
    copy = tmp_path / "ds"
    shutil.copytree(root, copy)
    path = layout.parquet_files(copy, layout.DATA_DIR)[0]  # iteration 1's: demonstrated
    table = pq.read_table(path)
    values = np.stack(table.column(layout.OPERATOR_ACTION).to_pylist()).astype(np.float32)
    values[0] += 1.0  # step 0 is a demonstration step: the operator acted
    column = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float32()), values.shape[1])
    pq.write_table(table.set_column(table.schema.get_field_index(layout.OPERATOR_ACTION), layout.OPERATOR_ACTION,
                                    column), path)
    assert any("on intervention steps operator.action differs from action" in p for p in validate(copy))


def test_a_dataset_without_takeover_features_reads_as_demonstrated_and_refuses_learned_steps(tmp_path, spec,
                                                                                               episodes):
    with DipaDataset.create(tmp_path / "ds", spec) as ds:
        ds.append_episodes(episodes[:1])
        ep = episodes[1]
        learned = Episode(state=ep.state, action=ep.action, disturbance=np.zeros_like(ep.action), mode=ep.mode,
                          iteration=1, intervention=np.arange(len(ep)) % 2 == 0, operator_mode=ep.mode,
                          operator_action=ep.action)
        with pytest.raises(DatasetError, match="no intervention feature"):
            ds.append_episodes([learned])
    ds = DipaDataset.open(tmp_path / "ds")
    assert not ds.has_takeover and layout.INTERVENTION not in ds.info["features"]
    [read] = ds.episodes()
    assert read.intervention is None and read.operator_steps.all()
    assert validate(tmp_path / "ds") == []


def test_takeover_options_are_refused_where_they_do_not_apply(tmp_path):
    with pytest.raises(DipaError, match="without takeover"):
        CollectConfig(task="reach", iteration=2, dataset=tmp_path / "x", method="dipa", takeover_margin=0.5)
    with pytest.raises(DipaError, match="margin"):
        CollectConfig(task="reach", iteration=2, dataset=tmp_path / "x", method="hg-dipa", takeover_margin=-1)


def test_dipa_run_refuses_a_takeover_margin_without_a_takeover_method(tmp_path):
    result = CliRunner().invoke(cli, ["run", "--task", "reach", "--methods", "dipa", "--takeover-margin", "1",
                                      "--out", str(tmp_path / "study")])
    assert result.exit_code == 2 and "takeover methods only" in result.stderr
    result = CliRunner().invoke(cli, ["run", "--task", "reach", "--methods", "hg-dipa", "--handback-steps", "0",
                                      "--out", str(tmp_path / "study")])
    assert result.exit_code == 2 and "hand-back steps" in result.stderr
    assert not (tmp_path / "study").exists()


def test_takeover_needs_the_previous_iteration_trained(tmp_path):
    root = tmp_path / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=2, method="hg-dipa"))
    before = sorted(p.name for p in root.rglob("*"))
    result = CliRunner().invoke(cli, ["collect", "--task", "reach", "--iter", "2", "--episodes", "2",
                                      "--method", "hg-dipa", "--dataset", str(root)])
    assert result.exit_code == 2 and "run `dipa train" in result.stderr
    assert sorted(p.name for p in root.rglob("*")) == before


def test_a_demonstration_spec_has_no_takeover_features():
    spec = DatasetSpec.from_task(load_task("reach"), method="dipa")
    assert not spec.takeover


# Through `dipa run` and the report ---------------------------------------------------------

@pytest.mark.slow
def test_a_tiny_run_of_hg_dipa_and_dipa_reports_the_takeover_burden(study):
    tables = json.loads((study / "report" / "tables" / "tables.json").read_text())
    burden = tables["demonstration-burden-and-test-success"]
    column = burden["header"].index("takeover steps per takeover episode [95 % interval]")
    rows = {row[0]: row for row in burden["rows"]}
    assert rows["dipa"][column] == "-"
    meta = json.loads((hg_dataset(study) / "meta" / "dipa.json").read_text())
    steps = [e["takeover"]["steps"] for e in meta["episodes"] if e["iteration"] == 2]
    assert len(steps) == 2 and rows["hg-dipa"][column].startswith(f"{np.mean(steps):.0f} [")
    per_iteration = tables["takeover-steps-per-takeover-episode-by-iteration"]
    assert per_iteration["header"] == ["method", "variant", "runs", "k = 2"]
    assert [row[0] for row in per_iteration["rows"]] == ["hg-dipa"]
    assert "Takeover steps per takeover episode by iteration" in (study / "report" / "report.md").read_text()


def test_sigma_compares_with_the_operator_s_intent_where_the_learned_system_drove():
    from dipa_cli.learning.disturbance import sigma_inputs

    class StaysInReach:
        """A mode policy that always prefers reach (mode 0) and an action policy giving zeros."""

        partial_automation, cycle = True, (0, 1)

        def mode_probs(self, states):
            return np.tile([0.9, 0.1], (len(states), 1))

        def manual_actions(self, states, modes):
            return np.zeros((len(states), 3), np.float32)

    task, ep = takeover_episode(lambda op: OperatorAsSystem(op, shift=0.2, frozen=True), handback=100)
    learned = ~ep.intervention
    assert learned.any() and ep.intervention.any()
    inputs = sigma_inputs(StaysInReach(), [ep], task, METHODS["hg-dipa-disturbed"])
    np.testing.assert_array_equal(inputs["demo_mode"], ep.operator_mode)
    np.testing.assert_array_equal(inputs["clean_action"], ep.operator_action)
    # where the learned system drove, what ran (its action, 0.2 off) is not the label
    np.testing.assert_allclose(ep.action[learned] - inputs["clean_action"][learned], 0.2, atol=1e-6)


def test_the_operators_disturbed_takeover_actions_keep_to_the_tasks_disturbance_bound(monkeypatch):
    """A task that bounds ε per step (a real robot's task file) bounds it in takeover episodes too."""
    bound = np.float32(0.01)
    monkeypatch.setattr(type(load_task("reach")), "disturbance_bound", property(lambda self: np.full(3, bound)))
    task = load_task("reach")
    operator = load_operator("scripted", task)
    env = task.make_env()
    try:
        ep = run_takeover_episode(task, env, OperatorAsSystem(operator, shift=1.0), operator, Takeover(0.25, 3),
                                  seed=3, disturbance=Disturbance([1.0] * 3, 3), rng=np.random.default_rng(0),
                                  iteration=2)
    finally:
        env.close()
    disturbed = ep.disturbance[ep.intervention]
    assert ep.intervention.any() and np.abs(disturbed).max() > bound / 2  # σ = 1 per step: the bound is what binds
    assert np.abs(ep.disturbance).max() <= bound + 1e-6
