"""The content manifest: kept exact by every commit, and ``dipa dataset verify`` finds what a copy lost."""

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import make_episode
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset, manifest
from dipa_cli.dataset.verify import verify
from dipa_cli.errors import DatasetError


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture
def root(tmp_path, spec):
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes([make_episode(rng, seed=i) for i in range(2)])
        ds.append_episode(make_episode(rng, seed=2))
    return root


def test_every_kind_of_commit_keeps_the_manifest_exact(root):
    assert manifest.load(root) == manifest.scan(root)
    with DipaDataset.open(root, write=True) as ds:
        ds.set_sigma(2, [0.1] * 4, full_covariance=False, provenance={"source": "manual"})
        assert manifest.load(root) == manifest.scan(root)
        ds.append_episode(make_episode(np.random.default_rng(1), iteration=2))
        assert len(list((root / "data").rglob("*.parquet"))) == 3
        ds.compact_all()  # deletes two data and two episodes files
    assert len(list((root / "data").rglob("*.parquet"))) == 1
    assert manifest.load(root) == manifest.scan(root)
    listed = set(manifest.load(root))
    assert "meta/manifest.json" not in listed and "meta/.dipa.lock" not in listed
    assert {"meta/info.json", "meta/dipa.json", "meta/stats.json", "meta/tasks.parquet",
            "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"} == listed
    assert verify(root).problems == []


def test_an_append_hashes_only_the_files_it_writes(root, monkeypatch):
    hashed = []
    real = manifest.file_entry
    monkeypatch.setattr(manifest, "file_entry", lambda path: hashed.append(path.name) or real(path))
    with DipaDataset.open(root, write=True) as ds:
        ds.append_episode(make_episode(np.random.default_rng(2)))
    # the two parquet files; the JSON files are hashed from the bytes written
    assert len(hashed) == 2 and all(".parquet" in name for name in hashed)


def test_verify_reports_each_difference_on_one_line(root):
    code, out, _ = run("dataset", "verify", "--dataset", root)
    assert code == 0 and "files match the manifest" in out

    data = root / "data/chunk-000/file-001.parquet"
    size = data.stat().st_size
    data.write_bytes(data.read_bytes()[:100])
    info = root / "meta/info.json"
    info.write_bytes(info.read_bytes().replace(b'"fps": 10', b'"fps": 11'))
    (root / "meta/stats.json").unlink()
    shutil.copy(root / "data/chunk-000/file-000.parquet", root / "data/chunk-000/file-007.parquet")
    (root / "dipa/evaluations/iter-001").mkdir(parents=True)
    (root / "dipa/evaluations/iter-001/metrics.json").write_text("{}")

    code, out, err = run("dataset", "verify", "--dataset", root)
    assert code == 2
    assert out.splitlines() == [
        f"truncated: data/chunk-000/file-001.parquet (100 of {size} bytes)",
        "altered: meta/info.json (content differs from the manifest)",
        "missing: meta/stats.json",
        "unlisted: data/chunk-000/file-007.parquet",
        "unlisted (not covered by the manifest): dipa/evaluations/iter-001/metrics.json",
    ]
    assert err.count("\n") == 1 and "4 problems" in err and "Traceback" not in err


def test_uncovered_artifacts_are_notes_and_checkpoints_are_recorded(root):
    policy = root / "dipa/policies/iter-001/seed-0"
    policy.mkdir(parents=True)
    (policy / "system.json").write_text("{}")
    (root / "dipa/timing.json").write_text("{}")
    report = verify(root)
    assert report.problems == ["unlisted: dipa/policies/iter-001/seed-0/system.json"]
    assert report.notes == ["unlisted (not covered by the manifest): dipa/timing.json"]

    with DipaDataset.open(root, write=True) as ds:
        ds.record_artifacts(root / "dipa/policies/iter-001")
    assert verify(root).problems == []
    (policy / "system.json").write_text('{"changed": true}')
    assert verify(root).problems == [
        "altered: dipa/policies/iter-001/seed-0/system.json (content differs from the manifest)"]
    (policy / "system.json").unlink()
    with DipaDataset.open(root, write=True) as ds:
        ds.record_artifacts(root / "dipa/policies/iter-001")
    assert "dipa/policies/iter-001/seed-0/system.json" not in manifest.load(root)


def test_a_dataset_without_a_manifest_gets_a_full_one_at_its_next_commit(root):
    (root / "meta/manifest.json").unlink()
    code, _, err = run("dataset", "verify", "--dataset", root)
    assert code == 2 and "has no meta/manifest.json" in err
    with DipaDataset.open(root, write=True) as ds:
        ds.set_sigma(2, [0.0] * 4, full_covariance=False, provenance={"source": "manual"})
    assert manifest.load(root) == manifest.scan(root) and len(manifest.load(root)) == 8


def test_a_damaged_manifest_is_one_line_and_blocks_commits(root):
    (root / "meta/manifest.json").write_text("{not json")
    code, _, err = run("dataset", "verify", "--dataset", root)
    assert code == 2 and "not a readable manifest" in err and err.count("\n") == 1
    before = sorted(p.name for p in root.rglob("*"))
    with pytest.raises(DatasetError, match="not a readable manifest"):  # a writer is refused before it records anything
        DipaDataset.open(root, write=True)
    assert sorted(p.name for p in root.rglob("*")) == before  # no temporary files left behind
    assert json.loads((root / "meta/info.json").read_text())["total_episodes"] == 3
