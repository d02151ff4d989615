"""``dipa dataset merge``: episodes of two machines in one dataset, or nothing written at all."""

import json
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import make_episode
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate
from dipa_cli.dataset.verify import verify


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def make_dataset(root, spec, seeds, sigma2=None, iteration2=False):
    rng = np.random.default_rng(seeds[0])
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes([make_episode(rng, length=20 + s, seed=s) for s in seeds])
        if sigma2 is not None:
            ds.set_sigma(2, sigma2, full_covariance=False, provenance={"source": "manual"})
        if iteration2:
            ds.append_episode(make_episode(rng, iteration=2, seed=99))
    return root


def test_merge_renumbers_and_keeps_provenance_and_sigma(tmp_path, spec):
    a = make_dataset(tmp_path / "a", spec, [0, 1], sigma2=[0.01] * 4, iteration2=True)
    b = make_dataset(tmp_path / "b", spec, [5, 6, 7])
    meta_b = json.loads((b / "meta/dipa.json").read_text())
    for entry in meta_b["episodes"]:
        entry |= {"host": "robot-pc", "operator": {"kind": "human", "id": "bob"}}
    (b / "meta/dipa.json").write_text(json.dumps(meta_b))  # as if recorded on another machine

    code, out, err = run("dataset", "merge", a, b, "--out", tmp_path / "c")
    assert code == 0, err
    assert "6 episodes" in out
    c = DipaDataset.open(tmp_path / "c")
    assert validate(c.root) == [] and verify(c.root).problems == []
    sources = DipaDataset.open(a).episodes() + DipaDataset.open(b).episodes()
    merged = c.episodes()
    assert [e.index for e in merged] == list(range(6))
    for got, want in zip(merged, sources):
        for field in ("state", "action", "disturbance", "mode"):
            assert np.array_equal(getattr(got, field), getattr(want, field))
        assert got.iteration == want.iteration
    entries = c.episodes_meta
    assert [e["origin"]["episode_index"] for e in entries] == [0, 1, 2, 0, 1, 2]
    assert entries[3]["origin"]["dataset"] == str(b.resolve())
    assert entries[4]["host"] == "robot-pc" and entries[4]["operator"] == {"kind": "human", "id": "bob"}
    original = DipaDataset.open(a).episodes_meta[1]
    assert {k: v for k, v in entries[1].items() if k != "origin"} == original
    assert c.sigma_history == DipaDataset.open(a).sigma_history  # A's Σ_1, Σ_2; B has Σ_1 only

    # a merged dataset merges again, keeping where each episode was first recorded
    code, _, err = run("dataset", "merge", tmp_path / "c", a, "--out", tmp_path / "d")
    assert code == 0, err
    assert DipaDataset.open(tmp_path / "d").episodes_meta[4]["origin"]["dataset"] == str(b.resolve())


@pytest.mark.parametrize("difference, message", [
    (lambda spec: replace(spec, task_config={"n_objects": 2}), "the task configuration differs"),
    (lambda spec: replace(spec, modes=[dict(m, manual=True) for m in spec.modes]), "the mode table differs"),
    (lambda spec: replace(spec, method="dart"), "the method differs"),
    (lambda spec: replace(spec, fps=20), "the fps differs"),
])
def test_a_different_configuration_is_refused_and_nothing_written(tmp_path, spec, difference, message):
    a = make_dataset(tmp_path / "a", spec, [0])
    b = make_dataset(tmp_path / "b", difference(spec), [1])
    code, _, err = run("dataset", "merge", a, b, "--out", tmp_path / "c")
    assert code == 2 and message in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


def test_different_sigma_for_a_common_iteration_is_refused(tmp_path, spec):
    a = make_dataset(tmp_path / "a", spec, [0], sigma2=[0.01] * 4)
    b = make_dataset(tmp_path / "b", spec, [1], sigma2=[0.02] * 4)
    code, _, err = run("dataset", "merge", a, b, "--out", tmp_path / "c")
    assert code == 2 and "Σ_2 entries differ" in err
    assert not (tmp_path / "c").exists()


def test_same_sigma_recorded_at_another_time_is_compatible(tmp_path, spec):
    a = make_dataset(tmp_path / "a", spec, [0], sigma2=[0.01] * 4)
    b = make_dataset(tmp_path / "b", spec, [1], sigma2=[0.01] * 4)
    meta = json.loads((b / "meta/dipa.json").read_text())
    meta["sigma_history"][1]["provenance"] |= {"host": "elsewhere", "created": "2020-01-01T00:00:00+00:00"}
    (b / "meta/dipa.json").write_text(json.dumps(meta))
    code, _, err = run("dataset", "merge", a, b, "--out", tmp_path / "c")
    assert code == 0, err


def test_an_existing_output_or_the_same_dataset_twice_is_refused(tmp_path, spec):
    a = make_dataset(tmp_path / "a", spec, [0])
    code, _, err = run("dataset", "merge", a, a, "--out", tmp_path / "c")
    assert code == 2 and "are the same dataset" in err
    code, _, err = run("dataset", "merge", a, tmp_path / "missing", "--out", tmp_path / "c")
    assert code == 2 and "does not exist" in err
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "notes.txt").write_text("mine")
    b = make_dataset(tmp_path / "b", spec, [1])
    code, _, err = run("dataset", "merge", a, b, "--out", tmp_path / "c")
    assert code == 2 and "already exists" in err
    assert [p.name for p in (tmp_path / "c").iterdir()] == ["notes.txt"]
