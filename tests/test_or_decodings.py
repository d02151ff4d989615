"""The o^R decodings of the Σ update: from the demonstrated previous mode, from the mode
policy's own previous prediction, the free arg-max; recorded, selectable, cross-fitted."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.errors import DipaError
from dipa_cli.learning.crossfit import crossfit_estimate, crossfit_sigma, train_fold_systems
from dipa_cli.learning.disturbance import (
    predicted_modes_on_data,
    switch_diagnostics,
    update_disturbance,
    wrong_mode_counts,
)
from dipa_cli.loop.run import RunConfig, run_experiment
from dipa_cli.methods import OR_DECODINGS, get_method, recorded_or_decoding
from dipa_cli.report.document import write_report
from dipa_cli.tasks import load_task

CYCLE = (0, 1, 2, 3)
# Modes 0 for 5 steps, 1 for 10, 2 for 5; φ is right everywhere but at t = 2 (arg-max 3, not
# the next mode) and t = 7, in the middle of mode 1, where it says 2 (the next mode of the cycle).
DEMO = np.repeat([0, 1, 2], [5, 10, 5])


def _probs():
    probs = np.full((len(DEMO), 4), 0.05)
    probs[np.arange(len(DEMO)), DEMO] = 0.85
    probs[2] = [0.3, 0.05, 0.05, 0.6]
    probs[7] = [0.05, 0.3, 0.6, 0.05]
    return probs


def test_own_previous_keeps_a_wrong_switch_far_from_a_demonstrated_one():
    probs = _probs()
    demonstrated = predicted_modes_on_data(probs, DEMO, CYCLE, "demonstrated-previous")
    own = predicted_modes_on_data(probs, DEMO, CYCLE, "own-previous")
    # From the operator's mode the error lasts one step; from its own it lasts until φ's mode
    # of the advanced-to mode comes: 2 from t = 7 to the demonstrated switch to 2 at t = 15.
    assert np.flatnonzero(demonstrated != DEMO).tolist() == [7]
    assert np.flatnonzero(own != DEMO).tolist() == list(range(7, 15))
    assert (own[7:15] == 2).all()
    distance, slip = switch_diagnostics(DEMO, own)
    assert wrong_mode_counts(own != DEMO, distance, slip) == {
        "steps": 20, "wrong": 8, "timing_slips": 1, "near_switch": 0, "away_from_switch": 7}
    distance, slip = switch_diagnostics(DEMO, demonstrated)
    assert wrong_mode_counts(demonstrated != DEMO, distance, slip)["away_from_switch"] == 1


def test_free_is_the_arg_max_of_phi():
    probs = _probs()
    free = predicted_modes_on_data(probs, DEMO, CYCLE, "free")
    np.testing.assert_array_equal(free, probs.argmax(axis=1))
    assert np.flatnonzero(free != DEMO).tolist() == [2, 7]  # the cycle-bound decodings cannot jump 0 → 3
    for decoding in ("demonstrated-previous", "own-previous"):
        assert predicted_modes_on_data(probs, DEMO, CYCLE, decoding)[2] == 0


def test_an_unknown_decoding_is_refused():
    with pytest.raises(DipaError, match="unknown o\\^R decoding 'sideways'"):
        predicted_modes_on_data(_probs(), DEMO, CYCLE, "sideways")


def test_old_provenance_reads_as_its_decoding():
    assert recorded_or_decoding({"constrained_modes": True}) == "demonstrated-previous"
    assert recorded_or_decoding({"constrained_modes": False}) == "free"
    assert recorded_or_decoding({}) == "demonstrated-previous"
    assert recorded_or_decoding({"or_decoding": "own-previous", "constrained_modes": True}) == "own-previous"


def _stub_systems(task, method):
    from test_disturbance import StubSystem

    return [StubSystem(task, method, seed) for seed in (0, 1)]


def test_each_decoding_is_recorded_and_counts_its_wrong_modes():
    from test_disturbance import _pick_place_episodes

    task, method = load_task("pick_place", n_objects=1), get_method("dipa")
    episodes, systems = _pick_place_episodes(), _stub_systems(task, method)
    for decoding in OR_DECODINGS:
        est = update_disturbance(systems, episodes, task, method, decoding=decoding)
        assert est.provenance["or_decoding"] == decoding
        assert est.provenance["constrained_modes"] == (decoding != "free")
        wrong = total = 0
        for system in systems:
            for ep in episodes:
                predicted = predicted_modes_on_data(system.mode_probs(ep.state), ep.mode, task.cycle, decoding)
                wrong += int((predicted != ep.mode).sum())
                total += len(ep)
        counts = est.wrong_modes
        assert (counts["steps"], counts["wrong"]) == (total, wrong)
        assert counts["timing_slips"] + counts["near_switch"] + counts["away_from_switch"] == wrong
        json.dumps(est.to_dict())
    default = update_disturbance(systems, episodes, task, method)
    assert default.provenance["or_decoding"] == "demonstrated-previous"


def test_dipa_minus_sigma_on_the_same_systems_is_recorded_beside_dipas():
    from test_disturbance import StubSystem, _pick_place_episodes

    def shared_network(system):  # DIPA's one action network serves every manual mode
        system._mode_offset[:] = 0
        return system

    task = load_task("pick_place", n_objects=1)
    episodes = _pick_place_episodes()
    dipa = update_disturbance([shared_network(s) for s in _stub_systems(task, get_method("dipa"))], episodes, task,
                              get_method("dipa"), decoding="own-previous")
    minus_method = get_method("dipa-minus")
    minus = update_disturbance([shared_network(StubSystem(task, minus_method, seed)) for seed in (0, 1)], episodes,
                               task, minus_method)
    recorded = dipa.provenance["dipa_minus"]
    np.testing.assert_allclose(recorded["sigma"], minus.sigma, rtol=1e-12)
    assert recorded["steps"] == minus.steps and recorded["trace"] == pytest.approx(minus.trace())


def test_held_out_with_each_decoding(tmp_path):
    from test_learning import QUICK, PointTask, make_episodes

    task, method = PointTask(), get_method("dipa")
    episodes = make_episodes(4, seed=11)
    with_dirs = {}
    for decoding in OR_DECODINGS:
        out = tmp_path / decoding
        est = crossfit_sigma(episodes, task, method, QUICK, out, folds=2, decoding=decoding)
        with_dirs[decoding] = (out, est)
        assert est.provenance["or_decoding"] == decoding
        assert est.provenance["estimate"] == "cross-fitted by episode"
    # Training the folds once and decoding three ways gives the same estimates.
    out = tmp_path / "once"
    fitted = train_fold_systems(episodes, task, method, QUICK, out, folds=2)
    for decoding, (_, est) in with_dirs.items():
        again = crossfit_estimate(fitted, task, method, decoding=decoding)
        np.testing.assert_array_equal(again.sigma, est.sigma)
        assert again.wrong_modes == est.wrong_modes
        # Each held-out step's mode comes from the fold system that never saw its episode.
        wrong = sum(int((predicted_modes_on_data(system.mode_probs(episodes[i].state), episodes[i].mode,
                                                 task.cycle, decoding) != episodes[i].mode).sum())
                    for system, held in zip(fitted.systems[0], fitted.fold_positions) for i in held)
        assert est.wrong_modes["wrong"] == wrong


def test_run_spec_names_of_existing_specs_are_unchanged():
    config = RunConfig(task="reach", methods=["dipa", "dipa:union-recorded", "dipa-minus", "dart", "bc",
                                              "dipa:predicted-manual"], out=Path("unused"), seeds=1)
    assert [r.name for r in config.runs()] == [
        "reach_dipa_seed-0", "reach_dipa+union-recorded_seed-0", "reach_dipa-minus_seed-0", "reach_dart_seed-0",
        "reach_bc_seed-0", "reach_dipa+predicted-manual_seed-0"]
    assert [r.label for r in config.runs()][:2] == ["dipa", "dipa (union-recorded)"]


def test_run_specs_with_decodings_and_estimates():
    config = RunConfig(task="reach", methods=["dipa:own-previous", "dipa:free:held-out", "dipa:held-out",
                                              "dipa:demonstrated-previous:in-sample", "dipa-minus:held-out",
                                              "dipa:union-recorded:own-previous"], out=Path("unused"), seeds=1)
    runs = config.runs()
    assert [r.name for r in runs] == [
        "reach_dipa+own-previous_seed-0", "reach_dipa+free+held-out_seed-0", "reach_dipa+held-out_seed-0",
        "reach_dipa_seed-0", "reach_dipa-minus+held-out_seed-0", "reach_dipa+union-recorded+own-previous_seed-0"]
    assert [(r.or_decoding, r.held_out) for r in runs] == [
        ("own-previous", False), ("free", True), (None, True), (None, False), (None, True), ("own-previous", False)]
    assert runs[1].label == "dipa (free, held-out)"


@pytest.mark.parametrize("entry, message", [
    ("dipa:sideways", "'sideways' is neither a Σ mask"),
    ("dipa:free:own-previous", "names two o^R decodings"),
    ("dipa-minus:own-previous", "does not use the mode policy"),
    ("bc:held-out", "injects no disturbance"),
])
def test_run_refuses_a_bad_method_entry_in_one_line(tmp_path, entry, message):
    result = CliRunner().invoke(cli, ["run", "--task", "reach", "--methods", entry, "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and result.stderr.startswith("error: ")
    assert not (tmp_path / "x").exists()


def test_update_disturbance_refuses_an_unknown_decoding_in_one_line(tmp_path):
    # given first, the decoding is checked before the folder (which, empty, is refused on its own)
    result = CliRunner().invoke(cli, ["update-disturbance", "--decoding", "sideways", "--dataset", str(tmp_path),
                                      "--iter", "1"])
    assert result.exit_code == 2 and result.stderr.startswith("error: ")
    assert len(result.stderr.strip().splitlines()) == 1 and "'sideways'" in result.stderr


def test_a_run_with_a_decoding_and_held_out_records_them_and_the_cli_selects_them(tmp_path):
    config = RunConfig(task="reach", methods=["dipa:own-previous:held-out"], out=tmp_path / "exp", iterations=1,
                       episodes=4, seeds=1, test_episodes=1, train={"epochs": 3, "patience": 3}, workers=1)
    run_experiment(config)
    root = tmp_path / "exp" / "reach_dipa+own-previous+held-out_seed-0"
    entry = json.loads((root / "meta" / "dipa.json").read_text())["sigma_history"][-1]["provenance"]
    assert (entry["or_decoding"], entry["estimate"]) == ("own-previous", "held-out")
    assert entry["estimator"]["or_decoding"] == "own-previous"
    assert set(entry["wrong_modes"]) == {"steps", "wrong", "timing_slips", "near_switch", "away_from_switch"}
    assert "trace" in entry["estimator"]["dipa_minus"]
    md = write_report(tmp_path / "exp")["markdown"].read_text()
    assert "| dipa (own-previous, held-out) |" in md
    # Re-estimated through the CLI with the old name of the default decoding: recorded as its new name.
    result = CliRunner().invoke(cli, ["update-disturbance", "--dataset", str(root), "--iter", "1",
                                      "--decoding", "constrained"])
    assert result.exit_code == 0, result.stderr
    assert "o^R decoded demonstrated-previous:" in result.stdout and "DIPA(-)'s Σ" in result.stdout
    entry = json.loads((root / "meta" / "dipa.json").read_text())["sigma_history"][-1]["provenance"]
    assert (entry["or_decoding"], entry["estimate"]) == ("demonstrated-previous", "in-sample")
    info = CliRunner().invoke(cli, ["dataset", "info", "--dataset", str(root)])
    assert info.exit_code == 0 and "demonstrated-previous" in info.stdout
