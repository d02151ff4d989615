"""``dipa view --save``: one episode as a Rerun recording, read back with rerun's own loader."""

import warnings

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import tree_digest
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from test_cameras import KEY, camera_dataset

rr = pytest.importorskip("rerun")


def read_recording(path) -> dict[str, dict]:
    """Entity path → its columns (the time series and the static names), via rerun's loader."""
    with warnings.catch_warnings():  # load_recording: deprecated in 0.32 for an experimental API
        warnings.simplefilter("ignore", DeprecationWarning)
        recording = rr.recording.load_recording(str(path))
    entities: dict[str, dict] = {}
    for chunk in recording.chunks():
        columns = chunk.to_record_batch().to_pydict()
        entities.setdefault(chunk.entity_path, {}).update(
            {k: v for k, v in columns.items() if not k.startswith("rerun.controls")})
    return entities


def test_view_saves_state_action_mode_disturbance_and_iteration(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes(episodes)
    before = tree_digest(root)
    out = tmp_path / "views" / "ep2.rrd"
    result = CliRunner().invoke(cli, ["view", "--dataset", str(root), "--episode", "2", "--save", str(out)])
    assert result.exit_code == 0, result.output
    assert tree_digest(root) == before

    entities = read_recording(out)
    ep = episodes[2]
    assert {"/state", "/action", "/disturbance", "/mode", "/iteration", "/mode_changes"} <= set(entities)
    for key, values, names in (("/state", ep.state, spec.state_names), ("/action", ep.action, spec.action_names),
                               ("/disturbance", ep.disturbance, spec.action_names)):
        np.testing.assert_allclose(np.array(entities[key]["Scalars:scalars"]), values, rtol=1e-6)
        assert entities[key]["SeriesLines:names"] == [names]
        assert entities[key]["frame_index"] == list(range(len(ep)))
    assert [m[0] for m in entities["/mode"]["Scalars:scalars"]] == ep.mode.tolist()
    assert entities["/iteration"]["Scalars:scalars"] == [[1.0]] * len(ep)
    switches = [0] + (np.flatnonzero(np.diff(ep.mode)) + 1).tolist()
    assert entities["/mode_changes"]["frame_index"] == switches
    assert entities["/mode_changes"]["TextLog:text"][1] == ["mode 1 reach (manual)"]
    assert not any("images" in path for path in entities)  # no cameras, no image entities


def test_view_shows_the_camera_frames_lerobot_decodes_beside_the_series(tmp_path, spec):
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "ds"
    episodes = camera_dataset(root, spec, seeds=[0, 1, 2], commits=2)  # episode 1: second in its file
    before = tree_digest(root)
    out = tmp_path / "ep1.rrd"
    result = CliRunner().invoke(cli, ["view", "--dataset", str(root), "--episode", "1", "--save", str(out)])
    assert result.exit_code == 0, result.output
    assert tree_digest(root) == before

    entities = read_recording(out)
    camera = entities[f"/{KEY}"]
    ep = episodes[1]
    assert camera["frame_index"] == entities["/mode"]["frame_index"] == list(range(len(ep)))
    assert camera["timestamp"] == entities["/mode"]["timestamp"]
    ((image_format,),) = camera["Image:format"]
    assert (image_format["width"], image_format["height"]) == (64, 48)
    shown = np.array(camera["Image:buffer"], np.uint8).reshape(len(ep), 48, 64, 3)

    lerobot = LeRobotDataset("local/cameras", root=root)
    first = lerobot.meta.episodes["dataset_from_index"][1]
    oracle = np.stack([np.rint(lerobot[i][KEY].numpy().transpose(1, 2, 0) * 255).astype(np.uint8)
                       for i in range(first, first + len(ep))])
    np.testing.assert_array_equal(shown, oracle)
    # the episode's own frames, not its neighbour's in the same file
    assert np.abs(shown.astype(int) - ep.images[KEY]).mean() < 3
    neighbour = episodes[0].images[KEY]
    assert np.abs(shown[:len(neighbour)].astype(int) - neighbour).mean() > 10


def test_view_refusals_write_nothing(tmp_path, spec, episodes):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes(episodes[:1])
    for args, message in (
            (["--episode", "3", "--save", str(tmp_path / "x.rrd")], "has episodes 0..0; no episode 3"),
            (["--episode", "0", "--save", str(root / "meta" / "x.rrd")], "is inside the dataset"),
            (["--episode", "0", "--save", str(tmp_path)], "is a folder; --save names the .rrd file")):
        result = CliRunner().invoke(cli, ["view", "--dataset", str(root), *args])
        assert result.exit_code == 2 and message in result.output, result.output
    assert list(tmp_path.glob("*.rrd")) == [] and list((root / "meta").glob("*.rrd")) == []
