"""NASA-TLX after a person's collection (``dipa collect --tlx``): six validated answers from
stdin, stored per operator and iteration in meta/dipa.json, kept by merge, shown by
``dataset info``; never asked when the collection was interrupted or another operator drove."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import tree_digest
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate
from dipa_cli.errors import DatasetError, DipaError
from dipa_cli.operators import tlx
from dipa_cli.rollout import collect as collect_module

ANSWERS = {"mental": 55, "physical": 10, "temporal": 40, "performance": 25, "effort": 50, "frustration": 30}


def human_collect(tmp_path, operator_id, *extra, input=None, iteration=1, episodes=2):
    """``dipa collect --operator human`` whose episodes end on Escape at once."""
    events = tmp_path / "events.json"
    events.write_text(json.dumps([{"episode": e, "step": 0, "key": "ESCAPE"} for e in range(episodes)]))
    result = CliRunner().invoke(cli, ["collect", "--task", "reach", "--iter", str(iteration), "--episodes",
                                      str(episodes), "--dataset", str(tmp_path / "ds"), "--operator", "human",
                                      "--operator-option", f"events={events}", "--operator-option",
                                      f"operator_id={operator_id}", *extra], input=input)
    return result.exit_code, result.stdout, result.stderr


def test_the_six_answers_are_asked_again_until_valid_and_stored_per_operator_and_iteration(tmp_path):
    # physical demand answered 12 (not a step of 5), "x", 105, then 10
    answers = "55\n12\nx\n105\n10\n40\n25\n50\n30\n"
    code, out, err = human_collect(tmp_path, "alice", "--tlx", input=answers)
    assert code == 0, err
    assert err.count("physical demand: give a whole number from 0 to 100 in steps of 5") == 3
    for title, question, low, high in tlx.SCALES.values():
        assert f"{title}: {question} (0 = {low}, 100 = {high})" in err
    raw = np.mean(list(ANSWERS.values()))
    assert out.splitlines()[1] == (f"{tmp_path / 'ds'}: NASA-TLX of alice for iteration 1: raw TLX {raw:.1f} "
                                   "(mental 55, physical 10, temporal 40, performance 25, effort 50, frustration 30)")
    ds = DipaDataset.open(tmp_path / "ds")
    [entry] = ds.workload
    assert entry["operator"] == {"kind": "human", "id": "alice"} and entry["iteration"] == 1
    assert entry["episodes"] == 2 and entry["ratings"] == ANSWERS and entry["raw_tlx"] == raw
    assert validate(tmp_path / "ds") == []
    verified = CliRunner().invoke(cli, ["dataset", "verify", "--dataset", str(tmp_path / "ds")])
    assert verified.exit_code == 0, verified.stderr  # written through a commit: the manifest knows the sidecar

    # bob, then alice again: one entry per collection, in order
    assert human_collect(tmp_path, "bob", "--tlx", input="0\n0\n0\n0\n0\n5\n")[0] == 0
    assert human_collect(tmp_path, "alice", "--tlx", input="100\n" * 6, iteration=1, episodes=1)[0] == 0
    workload = DipaDataset.open(tmp_path / "ds").workload
    assert [(w["operator"]["id"], w["episodes"], w["raw_tlx"]) for w in workload] == [
        ("alice", 2, raw), ("bob", 2, 5 / 6), ("alice", 1, 100.0)]
    info = CliRunner().invoke(cli, ["dataset", "info", "--dataset", str(tmp_path / "ds")]).stdout
    table = info.split("NASA-TLX for iter", 1)[1].splitlines()
    assert table[2].split() == ["1", "alice", "2", "3", f"{(raw + 100) / 2:.1f}", "78", "55", "70", "62", "75", "65"]
    assert table[3].split() == ["1", "bob", "1", "2", "0.8", "0", "0", "0", "0", "0", "5"]


def test_without_tlx_nothing_is_asked_and_old_datasets_stay_valid(tmp_path):
    code, out, err = human_collect(tmp_path, "alice", input="55\n" * 6)
    assert code == 0 and "NASA-TLX" not in err + out and len(out.splitlines()) == 1
    meta = json.loads((tmp_path / "ds" / "meta" / "dipa.json").read_text())
    assert "workload" not in meta and DipaDataset.open(tmp_path / "ds").workload == []
    assert validate(tmp_path / "ds") == []


def test_tlx_with_another_operator_is_refused_before_anything_is_written(tmp_path):
    result = CliRunner().invoke(cli, ["collect", "--task", "reach", "--iter", "1", "--episodes", "1", "--dataset",
                                      str(tmp_path / "ds"), "--tlx"], input="50\n" * 6)
    assert result.exit_code == 2 and result.stderr.count("\n") == 1
    assert "--tlx" in result.stderr and "--operator human" in result.stderr
    assert not (tmp_path / "ds").exists()


def test_answers_that_end_early_record_no_rating_but_keep_the_episodes(tmp_path):
    code, _, err = human_collect(tmp_path, "alice", "--tlx", input="55\n10\n")
    assert code == 2 and err.strip().splitlines()[-1] == (
        "error: NASA-TLX not recorded: no answer for temporal demand; the 2 episode(s) are kept")
    ds = DipaDataset.open(tmp_path / "ds")
    assert ds.num_episodes == 2 and ds.workload == []


def test_an_interrupted_collection_asks_nothing(tmp_path, monkeypatch):
    real = collect_module.run_operator_episode
    calls = []

    def interrupted_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(collect_module, "run_operator_episode", interrupted_second)
    code, out, err = human_collect(tmp_path, "alice", "--tlx", input="50\n" * 6)
    assert code != 0 and "NASA-TLX" not in out + err
    ds = DipaDataset.open(tmp_path / "ds")
    assert ds.num_episodes == 1 and ds.workload == []  # the finished episode is kept, nothing rated


@pytest.mark.parametrize("change, message", [
    (lambda w: w["ratings"].update(mental=12), "workload/0/ratings/mental: 12 is not a multiple of 5"),
    (lambda w: w["ratings"].update(effort=105), "workload/0/ratings/effort: 105 is greater than the maximum"),
    (lambda w: w["ratings"].pop("effort"), "'effort' is a required property"),
    (lambda w: w["operator"].update(kind="scripted"), "workload/0/operator/kind"),
])
def test_a_tampered_rating_is_refused_in_one_line(tmp_path, change, message):
    assert human_collect(tmp_path, "alice", "--tlx", input="50\n" * 6)[0] == 0
    path = tmp_path / "ds" / "meta" / "dipa.json"
    meta = json.loads(path.read_text())
    change(meta["workload"][0])
    path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="meta/dipa.json does not match its schema") as caught:
        DipaDataset.open(tmp_path / "ds")
    assert message in str(caught.value)


def test_merge_keeps_both_datasets_ratings(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    assert human_collect(tmp_path / "a", "alice", "--tlx", input="50\n" * 6)[0] == 0
    assert human_collect(tmp_path / "b", "bob", "--tlx", input="20\n" * 6)[0] == 0
    before = tree_digest(tmp_path / "a" / "ds")
    result = CliRunner().invoke(cli, ["dataset", "merge", str(tmp_path / "a" / "ds"), str(tmp_path / "b" / "ds"),
                                      "--out", str(tmp_path / "c")])
    assert result.exit_code == 0, result.stderr
    merged = DipaDataset.open(tmp_path / "c")
    assert [(w["operator"]["id"], w["raw_tlx"]) for w in merged.workload] == [("alice", 50.0), ("bob", 20.0)]
    assert merged.num_episodes == 4 and validate(tmp_path / "c") == []
    assert tree_digest(tmp_path / "a" / "ds") == before


def test_workload_entries_check_their_ratings():
    entry = tlx.workload_entry({"kind": "human", "id": "ann"}, 2, 3, {**ANSWERS, "effort": "45"})
    assert entry["ratings"]["effort"] == 45 and entry["raw_tlx"] == tlx.raw_tlx({**ANSWERS, "effort": 45})
    for bad in (True, 2.5, -5, "fifty"):
        with pytest.raises(DipaError, match="effort: give a whole number from 0 to 100 in steps of 5"):
            tlx.workload_entry({"kind": "human", "id": "ann"}, 2, 3, {**ANSWERS, "effort": bad})
    with pytest.raises(DipaError, match="needs a rating for each of"):
        tlx.workload_entry({"kind": "human", "id": "ann"}, 2, 3, {"mental": 5})
