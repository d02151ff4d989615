"""dipa and lerobot 0.6.1 read each other's datasets."""

import json

import numpy as np
import pytest

from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset import sidecar as sidecar_io
from dipa_cli.dataset.validate import validate
from dipa_cli.errors import DatasetError

lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
LeRobotDataset = lerobot_dataset.LeRobotDataset


def lerobot_features(spec, with_dipa_fields=True):
    feats = {
        "observation.state": {"dtype": "float32", "shape": (7,), "names": spec.state_names},
        "action": {"dtype": "float32", "shape": (4,), "names": spec.action_names},
    }
    if with_dipa_fields:
        feats["disturbance"] = {"dtype": "float32", "shape": (4,), "names": spec.action_names}
        feats["mode"] = {"dtype": "int64", "shape": (1,), "names": None}
        feats["iteration"] = {"dtype": "int64", "shape": (1,), "names": None}
    return feats


def write_with_lerobot(root, spec, episodes, with_dipa_fields=True):
    ds = LeRobotDataset.create("local/lerobot-written", fps=spec.fps, root=root, use_videos=False,
                               features=lerobot_features(spec, with_dipa_fields))
    for ep in episodes:
        for t in range(len(ep)):
            frame = {"observation.state": ep.state[t], "action": ep.action[t], "task": spec.task_name}
            if with_dipa_fields:
                frame |= {"disturbance": ep.disturbance[t], "mode": np.array([ep.mode[t]], np.int64),
                          "iteration": np.array([ep.iteration], np.int64)}
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


def test_dipa_dataset_loads_in_lerobot_with_identical_values(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes(episodes[:2])
        for ep in episodes[2:]:
            ds.append_episode(ep)
    lr = LeRobotDataset("local/dipa-written", root=root)
    assert lr.num_episodes == len(episodes)
    assert lr.num_frames == sum(len(e) for e in episodes)
    assert lr.fps == spec.fps
    frame = 0
    for ep in episodes:
        for t in range(len(ep)):
            item = lr[frame]
            np.testing.assert_array_equal(item["observation.state"].numpy(), ep.state[t])
            np.testing.assert_array_equal(item["action"].numpy(), ep.action[t])
            np.testing.assert_array_equal(item["disturbance"].numpy(), ep.disturbance[t])
            assert int(item["mode"]) == ep.mode[t] and int(item["iteration"]) == ep.iteration
            assert int(item["frame_index"]) == t and item["task"] == spec.task_name
            frame += 1
    all_actions = np.concatenate([e.action for e in episodes]).astype(np.float64)
    np.testing.assert_allclose(lr.meta.stats["action"]["mean"], all_actions.mean(0), rtol=1e-6)
    # the per-episode index LeRobot uses to slice episodes agrees with ours
    assert lr.meta.episodes["dataset_to_index"][-1] == lr.num_frames


def test_lerobot_written_dataset_with_sidecar_is_read_by_dipa(tmp_path, spec, episodes):
    root = tmp_path / "lr"
    write_with_lerobot(root, spec, episodes)
    meta = sidecar_io.new_sidecar(spec)
    meta["episodes"] = [{
        "episode_index": i, "iteration": 1, "length": len(ep), "operator": {"kind": "human", "id": "ana"},
        "seed": None, "success": True, "manual_steps": int(np.isin(ep.mode, [1, 3]).sum()),
        "mode_switches": ep.mode_switches, "duration_s": None, "host": "robot-pc",
        "created": "2026-12-01T10:00:00+00:00",
    } for i, ep in enumerate(episodes)]
    (root / "meta/dipa.json").write_text(json.dumps(meta))
    assert validate(root) == []
    ds = DipaDataset.open(root)
    back = ds.episodes()
    assert len(back) == len(episodes)
    for a, b in zip(episodes, back):
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.mode, b.mode)
        assert b.operator_kind == "human"
    with DipaDataset.open(root, write=True) as ds:  # and dipa can append to it
        ds.append_episode(episodes[0])
    assert validate(root) == []
    assert LeRobotDataset("local/x", root=root).num_episodes == len(episodes) + 1


def test_plain_lerobot_dataset_is_reported_clearly(tmp_path, spec, episodes):
    root = tmp_path / "plain"
    write_with_lerobot(root, spec, episodes[:1], with_dipa_fields=False)
    with pytest.raises(DatasetError, match=r"plain LeRobot dataset \(no mode, iteration, disturbance features\)"):
        DipaDataset.open(root)


def test_plain_lerobot_dataset_imports_with_one_manual_mode(tmp_path, spec, episodes):
    from click.testing import CliRunner

    from dipa_cli.cli import cli

    src = tmp_path / "plain"
    write_with_lerobot(src, spec, episodes[:2], with_dipa_fields=False)
    result = CliRunner().invoke(cli, ["dataset", "import-lerobot", str(src), "--out", str(tmp_path / "dipa")])
    assert result.exit_code == 0, result.output
    ds = DipaDataset.open(tmp_path / "dipa")
    assert validate(tmp_path / "dipa") == []
    assert ds.modes == [{"id": 0, "name": "manual", "manual": True}] and ds.cycle == [0]
    back = ds.episodes()
    assert [len(e) for e in back] == [len(e) for e in episodes[:2]]
    np.testing.assert_array_equal(back[1].action, episodes[1].action)
    assert not back[0].disturbance.any() and not back[0].mode.any()
    assert ds.episodes_meta[0]["manual_steps"] == len(episodes[0])
