"""``dipa dataset drop-episodes``: the remaining episodes unchanged and renumbered in one commit,
readable by LeRobot; unknown ids refused with nothing changed; a kill during the commit leaves
the old dataset or the new one."""

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import make_episode, tree_digest
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate
from dipa_cli.dataset.verify import verify


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def six_episodes(spec, root):
    """A dataset of six episodes in three data files (three appends, no compaction)."""
    rng = np.random.default_rng(3)
    episodes = [make_episode(rng, length=20 + 3 * i, iteration=1 + i // 3, seed=i) for i in range(6)]
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes(episodes[:2])
        ds.set_sigma(2, [0.01] * 4, full_covariance=False, provenance={"source": "manual"})
        ds.append_episodes(episodes[2:5])
        ds.append_episode(episodes[5])
    return episodes


def assert_same_episodes(ds, expected):
    got = ds.episodes()
    assert [e.index for e in got] == list(range(len(expected)))
    for a, b in zip(got, expected):
        for field in ("state", "action", "disturbance", "mode"):
            np.testing.assert_array_equal(getattr(a, field), np.asarray(getattr(b, field), getattr(a, field).dtype))
        assert (a.iteration, a.seed, a.success) == (b.iteration, b.seed, b.success)


def test_dropping_keeps_the_rest_renumbered_valid_and_verified(tmp_path, spec):
    root = tmp_path / "ds"
    episodes = six_episodes(spec, root)
    code, out, err = run("dataset", "drop-episodes", "--dataset", root, "--episode-ids", "1,3-4")
    assert code == 0, err
    assert out.strip() == f"{root}: dropped 3 episodes; 3 episodes, {20 + 26 + 35} frames remain"
    kept = [episodes[0], episodes[2], episodes[5]]
    assert validate(root) == [] and verify(root).problems == []
    ds = DipaDataset.open(root)
    assert (ds.num_episodes, ds.num_frames) == (3, sum(len(e) for e in kept))
    assert_same_episodes(ds, kept)
    assert [e["episode_index"] for e in ds.episodes_meta] == [0, 1, 2]
    assert [e["seed"] for e in ds.episodes_meta] == [0, 2, 5]
    assert ds.info["splits"] == {"train": "0:3"}
    assert len(list((root / "data").glob("*/*.parquet"))) == 1
    stats = DipaDataset.open(root).load_stats()
    actions = np.concatenate([e.action for e in kept]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-6)
    assert stats["index"]["max"][0] == ds.num_frames - 1 and stats["episode_index"]["max"][0] == 2

    # and once more on the result, which is one file now
    code, _, err = run("dataset", "drop-episodes", "--dataset", root, "--episode-ids", "0")
    assert code == 0, err
    assert validate(root) == [] and verify(root).problems == []
    assert_same_episodes(DipaDataset.open(root), kept[1:])


def test_lerobot_loads_the_result(tmp_path, spec):
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    root = tmp_path / "ds"
    episodes = six_episodes(spec, root)
    with DipaDataset.open(root, write=True) as ds:
        ds.drop_episodes([0, 4])
    kept = [episodes[i] for i in (1, 2, 3, 5)]
    lr = lerobot_dataset.LeRobotDataset("local/dropped", root=root)
    assert (lr.num_episodes, lr.num_frames) == (4, sum(len(e) for e in kept))
    ends = np.cumsum([len(e) for e in kept])
    assert list(lr.meta.episodes["dataset_from_index"]) == [0, *ends[:-1]]
    assert list(lr.meta.episodes["dataset_to_index"]) == list(ends)
    frame = int(ends[1]) + 4  # step 4 of the third remaining episode
    item = lr[frame]
    np.testing.assert_array_equal(item["action"].numpy(), kept[2].action[4].astype(np.float32))
    assert int(item["episode_index"]) == 2 and int(item["index"]) == frame and int(item["frame_index"]) == 4


@pytest.mark.parametrize("ids", ["6", "2,9-11", "0-5"])
def test_ids_that_cannot_be_dropped_are_one_line_and_change_nothing(tmp_path, spec, ids):
    root = tmp_path / "ds"
    six_episodes(spec, root)
    before = tree_digest(root)
    code, _, err = run("dataset", "drop-episodes", "--dataset", root, "--episode-ids", ids)
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1, err
    assert ("every episode" in err) if ids == "0-5" else ("has episodes 0..5" in err)
    assert tree_digest(root) == before


@pytest.mark.parametrize("ids", ["x", "3-", "5-2", "1,,2", "-1"])
def test_malformed_id_lists_are_refused(tmp_path, spec, ids):
    root = tmp_path / "ds"
    six_episodes(spec, root)
    before = tree_digest(root)
    code, _, err = run("dataset", "drop-episodes", "--dataset", root, "--episode-ids", ids)
    assert code == 2 and "--episode-ids" in err, err
    assert tree_digest(root) == before


CHILD = textwrap.dedent("""
    import sys
    from conftest import kill_at_replace
    from dipa_cli.dataset import DipaDataset

    root, kill_at = sys.argv[1], int(sys.argv[2])
    ds = DipaDataset.open(root, write=True)
    kill_at_replace(kill_at)
    ds.drop_episodes([1, 3, 4])
""")


@pytest.mark.parametrize("kill_at_replace", [1, 2, 3, 4, 5, 6, 7])
def test_a_kill_during_the_commit_leaves_the_old_or_the_new_dataset(tmp_path, spec, kill_at_replace):
    """Killed at the n-th ``os.replace`` of the drop: before, at and after the journal lands."""
    root = tmp_path / "ds"
    episodes = six_episodes(spec, root)
    proc = subprocess.run([sys.executable, "-c", CHILD, str(root), str(kill_at_replace)],
                          env={**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [
                              os.path.dirname(os.path.dirname(__file__)), os.path.dirname(__file__),
                              os.environ.get("PYTHONPATH")]))})
    assert proc.returncode == -signal.SIGKILL
    DipaDataset.open(root, write=True).close()  # the next writer finishes or sweeps the commit
    assert verify(root).problems == [] and validate(root) == []
    ds = DipaDataset.open(root)
    assert ds.num_episodes in (6, 3)
    if kill_at_replace == 1:  # the journal had not landed: the old dataset
        assert ds.num_episodes == 6
    assert_same_episodes(ds, episodes if ds.num_episodes == 6 else [episodes[0], episodes[2], episodes[5]])
