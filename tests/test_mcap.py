"""MCAP export and import: round trip, readability, ROS 2 recordings, resampling, bad input."""

import json

import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.writer import Writer

from conftest import tree_digest
from dipa_cli.cli import cli
from dipa_cli.dataset import DatasetSpec, DipaDataset, Episode
from dipa_cli.dataset.validate import validate
from dipa_cli.tasks.registry import load_task

FIELDS = ("state", "action", "disturbance", "mode")


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def reach_episode(rng, length, seed):
    """A reach-shaped episode (5-D state, 3-D action; mode 0 manual, then 1 automatic)."""
    mode = (np.arange(length) >= length - 4).astype(np.int64)
    return Episode(state=rng.normal(size=(length, 5)), action=rng.normal(size=(length, 3)),
                   disturbance=rng.normal(scale=0.1, size=(length, 3)) * (mode == 0)[:, None], mode=mode,
                   iteration=1, seed=seed, success=seed % 2 == 1)


@pytest.fixture
def source(tmp_path):
    root = tmp_path / "source"
    rng = np.random.default_rng(3)
    with DipaDataset.create(root, DatasetSpec.from_task(load_task("reach"), method="dipa")) as ds:
        ds.append_episodes([reach_episode(rng, length=25 + 3 * i, seed=i) for i in range(4)])
    return root


@pytest.fixture
def exported(tmp_path, source):
    out = tmp_path / "rec.mcap"
    code, _, err = run("export-mcap", "--dataset", source, "--out", out)
    assert code == 0, err
    return out


EXPORT_MAPPING = {
    "encoding": "json",
    "state": {"topic": "/dipa/state", "field": "values"},
    "action": {"topic": "/dipa/action", "field": "values"},
    "disturbance": {"topic": "/dipa/disturbance", "field": "values"},
    "mode": {"topic": "/dipa/mode", "field": "mode"},
    "success": {"topic": "/dipa/success", "field": "success"},
    "episode": {"topic": "/dipa/state", "field": "episode_index"},
    "operator": {"kind": "human", "id": "alice"},
}


def write_mapping(tmp_path, mapping, name="map.json"):
    path = tmp_path / name
    path.write_text(json.dumps(mapping))
    return path


def assert_same_episodes(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        for field in FIELDS:
            assert np.array_equal(getattr(g, field), getattr(w, field)), field
        assert g.success == w.success


def test_export_import_round_trip_gives_the_same_values(tmp_path, source, exported):
    code, _, err = run("import-mcap", exported, "--dataset", tmp_path / "copy", "--iter", 1)
    assert code == 0, err
    copy = DipaDataset.open(tmp_path / "copy")
    assert_same_episodes(copy.episodes(), DipaDataset.open(source).episodes())
    assert (copy.task_name, copy.task_config, copy.fps) == ("reach", DipaDataset.open(source).task_config, 10)
    assert validate(copy.root) == []

    # with a mapping file, into the source dataset itself: the episodes come again
    mapping = write_mapping(tmp_path, EXPORT_MAPPING)
    code, _, err = run("import-mcap", exported, "--dataset", source, "--iter", 1, "--map", mapping)
    assert code == 0, err
    ds = DipaDataset.open(source)
    assert_same_episodes(ds.episodes()[4:], ds.episodes()[:4])
    assert ds.episodes_meta[4]["operator"] == {"kind": "human", "id": "alice"}
    assert ds.episodes_meta[4]["duration_s"] == pytest.approx(2.4)  # 25 frames at 10 fps: 0 .. 2.4 s


def test_exported_file_is_plain_mcap_with_json_schemas(exported, source):
    with open(exported, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        validators = {c.topic: jsonschema.Draft202012Validator(json.loads(summary.schemas[c.schema_id].data))
                      for c in summary.channels.values()}
        assert all(summary.schemas[c.schema_id].encoding == "jsonschema" and c.message_encoding == "json"
                   for c in summary.channels.values())
        counts, times = {}, []
        for _, channel, message in reader.iter_messages(log_time_order=True):
            body = json.loads(message.data)
            validators[channel.topic].validate(body)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/dipa/state" and body["episode_index"] == 1:
                times.append(message.log_time)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    frames = DipaDataset.open(source).num_frames
    assert counts == {"/dipa/state": frames, "/dipa/action": frames, "/dipa/disturbance": frames,
                      "/dipa/mode": frames, "/dipa/iteration": frames, "/dipa/success": 2}
    assert np.all(np.diff(times) == 100_000_000)  # 10 fps
    assert json.loads(metadata["dipa.task"]["modes"]) == DipaDataset.open(source).modes
    assert json.loads(metadata["dipa.sigma_history"]["json"])[0]["iteration"] == 1
    assert len(json.loads(metadata["dipa.episodes"]["json"])) == 4

    code, _, err = run("export-mcap", "--dataset", source, "--out", exported.with_name("some.mcap"),
                       "--episode-ids", "1,3")
    assert code == 0, err
    with open(exported.with_name("some.mcap"), "rb") as f:
        indices = {json.loads(m.data)["episode_index"] for _, _, m in make_reader(f).iter_messages()}
    assert indices == {1, 3}


def write_ros2_recording(path):
    """A teleop recording as a ROS 2 bag would hold it: state at 20 Hz, commands at 10 Hz,
    a mode button pressed twice, CDR-encoded."""
    from mcap_ros2.writer import Writer as Ros2Writer

    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        vector = writer.register_msgdef("dipa_test/msg/Vector", "float64[] data")
        button = writer.register_msgdef("std_msgs/msg/Bool", "bool data")
        t0 = 1_700_000_000_000_000_000  # epoch nanoseconds, as on a robot
        for i in range(41):  # 2 s of state
            t = t0 + i * 50_000_000
            writer.write_message("/robot/state", vector, {"data": [i * 0.5, 1.0, 2.0, 3.0, 4.0]}, log_time=t)
            if i % 2 == 0:
                writer.write_message("/teleop/cmd", vector, {"data": [float(i), 0.0, 0.0]}, log_time=t)
        for t_press, value in ((0.5, True), (0.55, False), (1.25, True), (1.3, False)):
            writer.write_message("/teleop/mode_button", button, {"data": value}, log_time=t0 + int(t_press * 1e9))
        writer.finish()


ROS2_MAPPING = {
    "encoding": "ros2",
    "state": {"topic": "/robot/state", "field": "data"},
    "action": {"topic": "/teleop/cmd", "field": "data"},
    "mode": {"topic": "/teleop/mode_button", "field": "data", "as": "presses"},
}


def test_ros2_recording_is_resampled_to_the_dataset_fps(tmp_path, source):
    recording = tmp_path / "teleop.mcap"
    write_ros2_recording(recording)
    mapping = write_mapping(tmp_path, ROS2_MAPPING)
    code, _, err = run("import-mcap", recording, "--dataset", source, "--iter", 1, "--map", mapping)
    assert code == 0, err
    ds = DipaDataset.open(source)
    ep = ds.episodes()[-1]
    assert len(ep) == 21  # 0 .. 2 s at 10 fps
    assert np.allclose(ep.state[:, 0], np.arange(21) * 1.0)  # state at 20 Hz, linear: x = 10 t
    assert np.array_equal(ep.action[:, 0], np.arange(21) * 2.0)
    # two presses: 0 → 1 at 0.5 s, 1 → 0 at 1.25 s (taking effect at the next frame)
    assert ep.mode.tolist() == [0] * 5 + [1] * 8 + [0] * 8
    assert ds.episodes_meta[-1]["operator"] == {"kind": "human", "id": "mcap:teleop"}
    assert validate(source) == []


def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


def with_other_encoding(tmp_path):
    path = tmp_path / "msgpack.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema(name="x", encoding="jsonschema", data=b"{}")
        for topic in sorted({stream["topic"] for stream in EXPORT_MAPPING.values() if isinstance(stream, dict)
                             and "topic" in stream}):
            channel = writer.register_channel(topic=topic, message_encoding="msgpack", schema_id=schema)
            writer.add_message(channel_id=channel, log_time=0, publish_time=0, data=b"\x80")
        writer.finish()
    return path


@pytest.mark.parametrize("case, message", [
    ("truncated", "is not a complete MCAP file"),
    ("missing topic", "has no topic /robot/joints"),
    ("unknown mapping encoding", "unknown encoding 'protobuf'"),
    ("other channel encoding", "has message encoding 'msgpack'"),
    ("missing field", "field 'position' is not in the messages on /dipa/state (message 0 has fields"),
    ("wrong width", "give 3 values, the dataset's state has 5"),
    ("bad mode", "not a mode of the dataset"),
    ("not json", "is not valid JSON"),
])
@pytest.mark.parametrize("target", ["existing", "new"])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, source, exported, case, message, target):
    recording, mapping = exported, dict(EXPORT_MAPPING, task={"name": "reach"})
    if case == "truncated":
        recording = truncate(exported)
    elif case == "missing topic":
        mapping["state"] = {"topic": "/robot/joints", "field": "position"}
    elif case == "unknown mapping encoding":
        mapping["encoding"] = "protobuf"
    elif case == "other channel encoding":
        recording = with_other_encoding(tmp_path)
    elif case == "missing field":
        mapping["state"] = {"topic": "/dipa/state", "field": "position"}
    elif case == "wrong width":
        mapping["state"] = {"topic": "/dipa/state", "fields": ["values.0", "values.1", "values.2"]}
    elif case == "bad mode":
        mapping["mode"] = {"topic": "/dipa/state", "field": "frame_index"}
    map_path = write_mapping(tmp_path, mapping)
    if case == "not json":
        map_path.write_text("{encoding: json")
    dataset = source if target == "existing" else tmp_path / "new"
    before = tree_digest(source)
    code, out, err = run("import-mcap", recording, "--dataset", dataset, "--iter", 1, "--map", map_path)
    assert code == 2, out
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert tree_digest(source) == before
    assert not (tmp_path / "new").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_import_checks_iteration_and_task(tmp_path, source, exported):
    code, _, err = run("import-mcap", exported, "--dataset", source, "--iter", 3)
    assert code == 2 and "import as iteration 2 at most" in err
    code, _, err = run("import-mcap", exported, "--dataset", source, "--iter", 2)
    assert code == 2 and "Σ_2 is not in" in err
    code, _, err = run("import-mcap", exported, "--dataset", tmp_path / "new", "--iter", 2)
    assert code == 2 and "starts at iteration 1" in err
    mapping = write_mapping(tmp_path, EXPORT_MAPPING)
    code, _, err = run("import-mcap", exported, "--dataset", tmp_path / "new", "--iter", 1, "--map", mapping)
    assert code == 2 and "names no task" in err
    mapping = write_mapping(tmp_path, dict(EXPORT_MAPPING, task={"name": "reach", "config": {"max_steps": 30}}))
    code, _, err = run("import-mcap", exported, "--dataset", source, "--iter", 1, "--map", mapping)
    assert code == 2 and "the mapping names reach" in err
    code, _, err = run("export-mcap", "--dataset", source, "--out", tmp_path / "x.mcap", "--episode-ids", "2,9")
    assert code == 2 and "no episode 9" in err and not (tmp_path / "x.mcap").exists()
