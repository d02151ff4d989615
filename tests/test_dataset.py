"""The dataset format: round trip, atomic appends, the lock, Σ history, validation."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import make_episode
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate
from dipa_cli.errors import DatasetError, DatasetLockedError


def assert_same_episode(a, b):
    for field in ("state", "action", "disturbance", "mode"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.iteration == b.iteration


def test_round_trip_and_selection(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes(episodes[:2])
        ds.append_episode(make_episode(np.random.default_rng(1), iteration=1, seed=9))
    ds = DipaDataset.open(root)
    assert ds.num_episodes == 3
    assert ds.num_frames == sum(len(e) for e in episodes[:2]) + 40
    back = ds.episodes()
    for a, b in zip(episodes[:2], back):
        assert_same_episode(a, b)
    assert [e.index for e in back] == [0, 1, 2]
    assert ds.episodes_meta[1]["manual_steps"] == int(np.isin(episodes[1].mode, [1, 3]).sum())
    assert ds.episodes_meta[1]["mode_switches"] == 3
    assert ds.episodes_meta[0]["operator"] == {"kind": "scripted", "id": "test-op"}
    assert validate(root) == []


def test_select_by_iteration(tmp_path, spec):
    rng = np.random.default_rng(0)
    with DipaDataset.create(tmp_path / "ds", spec) as ds:
        ds.append_episode(make_episode(rng, iteration=1))
        ds.set_sigma(2, [0.1, 0.1, 0.1, 0.0], full_covariance=False, provenance={"source": "manual"})
        ds.append_episode(make_episode(rng, iteration=2))
        ds.append_episode(make_episode(rng, iteration=2))
    ds = DipaDataset.open(tmp_path / "ds")
    assert [e.iteration for e in ds.episodes([2])] == [2, 2]
    assert [e.index for e in ds.episodes([1])] == [0]
    assert ds.iterations == [1, 2]
    np.testing.assert_allclose(ds.sigma(2), [0.1, 0.1, 0.1, 0.0])
    assert ds.sigma(3) is None


def test_stats_match_the_data(tmp_path, spec, episodes):
    with DipaDataset.create(tmp_path / "ds", spec) as ds:
        for ep in episodes:
            ds.append_episode(ep)
    stats = json.loads((tmp_path / "ds/meta/stats.json").read_text())
    actions = np.concatenate([e.action for e in episodes]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats["action"]["std"], actions.std(0), rtol=1e-9)
    np.testing.assert_allclose(stats["action"]["min"], actions.min(0))
    assert stats["action"]["count"] == [len(actions)]


def test_compact_merges_files_and_keeps_values(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        for ep in episodes:
            ds.append_episode(ep)
        assert len(list((root / "data").rglob("*.parquet"))) == 4
        ds.compact()
    assert len(list((root / "data").rglob("*.parquet"))) == 1
    assert len(list((root / "meta/episodes").rglob("*.parquet"))) == 1
    assert validate(root) == []
    for a, b in zip(episodes, DipaDataset.open(root).episodes()):
        assert_same_episode(a, b)
    with DipaDataset.open(root, write=True) as ds:  # appending after a compaction
        ds.append_episode(episodes[0])
    assert validate(root) == [] and DipaDataset.open(root).num_episodes == 5


def test_second_writer_is_refused(tmp_path, spec):
    root = tmp_path / "ds"
    first = DipaDataset.create(root, spec)
    with pytest.raises(DatasetLockedError, match="being written by process"):
        DipaDataset.open(root, write=True)
    first.close()
    DipaDataset.open(root, write=True).close()


def test_read_only_dataset_refuses_writes(tmp_path, spec, episodes):
    DipaDataset.create(tmp_path / "ds", spec).close()
    ds = DipaDataset.open(tmp_path / "ds")
    with pytest.raises(DatasetError, match="write=True"):
        ds.append_episode(episodes[0])


@pytest.mark.parametrize("breakage, message", [
    (lambda ep: setattr(ep, "action", np.where(np.arange(ep.action.size).reshape(ep.action.shape) == 5, np.nan,
                                               ep.action).astype(np.float32)), "action has NaN"),
    (lambda ep: setattr(ep, "mode", np.full_like(ep.mode, 7)), r"modes \[7\] are not in the mode table"),
    (lambda ep: setattr(ep, "state", ep.state[:, :5]), r"state has shape \(40, 5\)"),
    (lambda ep: setattr(ep, "disturbance", np.ones_like(ep.disturbance)), "non-zero on automatic steps"),
])
def test_bad_episode_is_refused_and_nothing_changes(tmp_path, spec, breakage, message):
    from conftest import tree_digest

    root = tmp_path / "ds"
    rng = np.random.default_rng(3)
    with DipaDataset.create(root, spec) as ds:
        ds.append_episode(make_episode(rng))
    before = tree_digest(root)
    bad = make_episode(rng)
    breakage(bad)
    with DipaDataset.open(root, write=True) as ds, pytest.raises(DatasetError, match=message):
        ds.append_episode(bad)
    assert tree_digest(root) == before


def test_validate_finds_a_wrong_dtype_and_a_bad_mode(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        ds.append_episode(episodes[0])
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    state = table.column("observation.state").combine_chunks()
    as_double = pa.FixedSizeListArray.from_arrays(state.flatten().cast(pa.float64()), 7)
    pq.write_table(table.set_column(0, "observation.state", as_double), path)
    assert any("holds double, expected float32" in p for p in validate(root))

    table = table.set_column(table.schema.get_field_index("mode"), "mode", pa.array(np.full(len(table), 9)))
    pq.write_table(table, path)
    assert any("modes [9] are not in the mode table" in p for p in validate(root))


def test_validate_finds_broken_index_continuity(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes(episodes[:2])
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    index = table.column("index").to_numpy().copy()
    index[10:] += 1
    pq.write_table(table.set_column(table.schema.get_field_index("index"), "index", pa.array(index)), path)
    problems = validate(root)
    assert any("index is not contiguous" in p for p in problems)


def test_truncated_parquet_is_reported(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        ds.append_episode(episodes[0])
    path = root / "data/chunk-000/file-000.parquet"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert any("cannot be read" in p for p in validate(root))
    with pytest.raises(DatasetError, match="cannot be read"):
        DipaDataset.open(root).episodes()


def test_sigma_history_checks(tmp_path, spec):
    with DipaDataset.create(tmp_path / "ds", spec) as ds:
        with pytest.raises(DatasetError, match="before Σ_2"):
            ds.set_sigma(3, [0.0] * 4, full_covariance=False, provenance={"source": "manual"})
        with pytest.raises(DatasetError, match="shape"):
            ds.set_sigma(2, [0.0] * 3, full_covariance=False, provenance={"source": "manual"})
        ds.set_sigma(2, np.eye(4) * 0.01, full_covariance=True, provenance={"source": "manual"})
        ds.set_sigma(2, [0.02] * 4, full_covariance=False, provenance={"source": "manual"})
    ds = DipaDataset.open(tmp_path / "ds")
    assert [s["iteration"] for s in ds.sigma_history] == [1, 2]
    np.testing.assert_allclose(ds.sigma(2), [0.02] * 4)
    assert ds.sigma_history[1]["provenance"]["host"]


def test_create_refuses_a_non_empty_folder(tmp_path, spec):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not empty"):
        DipaDataset.create(tmp_path / "ds", spec)
    assert (tmp_path / "ds" / "notes.txt").read_text() == "keep me"


def test_compact_all_merges_files_of_earlier_sessions(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    DipaDataset.create(root, spec).close()
    for ep in episodes:  # one writer session per episode, as interrupted collections leave it
        with DipaDataset.open(root, write=True) as ds:
            ds.append_episode(ep)
            ds.compact()  # nothing to merge within one session
    assert len(list((root / "data").rglob("*.parquet"))) == 4
    with DipaDataset.open(root, write=True) as ds:
        assert ds.compact_all() == 4
    assert len(list((root / "data").rglob("*.parquet"))) == 1
    assert validate(root) == []
    for a, b in zip(episodes, DipaDataset.open(root).episodes()):
        assert_same_episode(a, b)


def test_the_episodes_table_is_what_pyarrow_makes_of_the_same_rows():
    """meta/episodes columns are built from the statistics' arrays directly; pyarrow's own
    conversion of the same rows as Python lists is the oracle (types and values)."""
    import pyarrow as pa

    from dipa_cli.dataset.io_utils import episodes_table as _episodes_table

    rng = np.random.default_rng(0)
    rows = [{"episode_index": i, "tasks": ["pick"], "length": 10 + i, "videos/cam/from_timestamp": 0.5 * i,
             "stats/action/mean": rng.normal(size=4), "stats/action/count": np.array([10 + i]),
             "stats/cam/q50": rng.random((3, 1, 1)), "stats/cam/count": np.array([5])} for i in range(3)]
    as_lists = [{k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in row.items()} for row in rows]
    ours, theirs = _episodes_table(rows), pa.Table.from_pylist(as_lists)
    assert ours.schema.equals(theirs.schema) and ours.equals(theirs)


def test_episodes_table_lists_are_the_per_column_lists_of_each_statistic():
    from dipa_cli.dataset.io_utils import _nested_lists
    from dipa_cli.dataset.io_utils import episodes_table as _episodes_table

    rng = np.random.default_rng(3)
    rows = [{"episode_index": i, "tasks": ["t"], "dataset_from_index": 10 * i, "from_timestamp": 0.5 * i,
             "stats/observation.state/mean": rng.normal(size=11), "stats/observation.state/count": np.array([7 + i]),
             "stats/action/min": rng.normal(size=4).astype(np.float32), "stats/mode/max": rng.normal(size=1),
             "stats/observation.images.top/mean": rng.random((3, 1, 1))} for i in range(4)]
    for some in (rows[:1], rows):
        table = _episodes_table(some)
        assert table.column_names == list(some[0])
        for name in table.column_names:
            if name.startswith("stats/"):
                leaf = pa.int64() if name.endswith("/count") else pa.float64()
                expected = _nested_lists(np.stack([r[name] for r in some]), leaf)
                assert table.column(name).type == expected.type
                assert table.column(name).to_pylist() == expected.to_pylist()
        assert table.column("from_timestamp").type == pa.float64()
        assert table.column("dataset_from_index").to_pylist() == [r["dataset_from_index"] for r in some]
