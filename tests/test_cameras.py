"""Camera streams: offscreen renders recorded as LeRobot video features, and every command
that carries a dataset (validate, verify, merge, drop-episodes) carrying them too."""

import hashlib
import json
import os
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from conftest import make_episode, tree_digest
from dipa_cli.cli import cli
from dipa_cli.convert.merge import merge_datasets
from dipa_cli.dataset import DatasetSpec, DipaDataset, layout, video
from dipa_cli.dataset.validate import validate
from dipa_cli.dataset.verify import verify

KEY = "observation.images.overview"
MAX_MEAN_ABS_ERROR = 3.0
"""The codec's tolerance: AV1 at LeRobot's defaults (crf 30, yuv420p) keeps the mean absolute
error per pixel and channel of each decoded frame below 3 of 255 (measured: about 1.5 on the
reach and pick-and-place renders)."""


def frame_errors(decoded: np.ndarray, rendered: np.ndarray) -> np.ndarray:
    """Mean absolute error per pixel and channel of each frame, on the 0-255 scale."""
    diff = np.abs(decoded.astype(np.float64) - rendered.astype(np.float64))
    return diff.reshape(len(diff), -1).mean(axis=1)


def rendered_episodes(n: int, size=(64, 48)):
    """``n`` scripted reach episodes with the overview camera rendered at ``size`` (W, H)."""
    from dipa_cli.methods import get_method
    from dipa_cli.operators.registry import load_operator
    from dipa_cli.rollout.collect import resolve_task
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode

    task = resolve_task("reach", {}, get_method("bc"))
    env = task.make_env()
    operator = load_operator("scripted", task)
    operator.attach(env, iteration=1, sigma=np.zeros(3))
    episodes = [run_operator_episode(task, env, operator, seed=s, disturbance=Disturbance(None, 3),
                                     rng=np.random.default_rng(s), iteration=1, cameras=("overview",),
                                     camera_size=size) for s in range(n)]
    env.close()
    return task, episodes


def synthetic_frames(length: int, seed: int, shape=(48, 64)) -> np.ndarray:
    """A smooth image with a square moving across it: what a codec keeps well, different per seed."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w]
    frames = np.empty((length, h, w, 3), np.uint8)
    for t in range(length):
        frame = np.stack([x * 255 // w, y * 255 // h, np.full_like(x, 40 * seed % 255)], axis=-1)
        left = (3 * t + 7 * seed) % (w - 12)
        frame[10:22, left:left + 12] = (250, 250, 250)
        frames[t] = frame
    return frames


def camera_dataset(root, spec, seeds, commits=1):
    """A toy dataset with one camera: an episode per seed, in ``commits`` commits."""
    rng = np.random.default_rng(sum(seeds))
    episodes = []
    for s in seeds:
        ep = make_episode(rng, length=20 + 3 * s, seed=s)
        ep.images = {KEY: synthetic_frames(len(ep), s)}
        episodes.append(ep)
    with DipaDataset.create(root, spec, cameras={"overview": (48, 64)}) as ds:
        ds.set_sigma(1, np.zeros(4), full_covariance=False, provenance={"source": "initial"})
        for batch in np.array_split(np.arange(len(episodes)), commits):
            ds.append_episodes([episodes[i] for i in batch])
    return episodes


def decoded(root) -> dict[int, np.ndarray]:
    ds = DipaDataset.open(root)
    return {ep.index: ds.episode_frames(ep, KEY) for ep in ds.iter_episodes()}


@pytest.mark.slow
def test_rendered_frames_decode_through_lerobot_within_the_codec_tolerance(tmp_path):
    from lerobot.datasets import LeRobotDataset

    task, episodes = rendered_episodes(3, size=(128, 96))
    root = tmp_path / "ds"
    with DipaDataset.create(root, DatasetSpec.from_task(task, method="bc"), cameras={"overview": (96, 128)}) as ds:
        ds.set_sigma(1, np.zeros(3), full_covariance=False, provenance={"source": "initial"})
        ds.append_episodes(episodes[:2])  # two episodes in one file, the third in another
        ds.append_episodes(episodes[2:])
    assert validate(root) == []
    assert verify(root).problems == []
    info = json.loads((root / "meta/info.json").read_text())
    feature = info["features"][KEY]
    assert (feature["dtype"], feature["shape"], feature["names"]) == ("video", [96, 128, 3],
                                                                      ["height", "width", "channels"])
    assert feature["info"]["video.codec"] == "av1" and feature["info"]["is_depth_map"] is False
    assert info["video_path"] == layout.VIDEO_PATH

    lerobot = LeRobotDataset("local/cameras", root=root)
    rendered = np.concatenate([ep.images[KEY] for ep in episodes])
    assert len(lerobot) == len(rendered)
    frames = np.stack([np.rint(lerobot[i][KEY].numpy().transpose(1, 2, 0) * 255) for i in range(len(lerobot))])
    errors = frame_errors(frames, rendered)
    assert errors.max() < MAX_MEAN_ABS_ERROR
    # the frames are the episode's own, in order: a neighbouring frame is farther off
    # each frame is its step's, not a neighbour's: on the pixels that changed from one step to
    # the next, the decoded frames are nearer their own renders than the ones before
    changed = np.abs(np.diff(rendered.astype(int), axis=0)).max(axis=-1) > 40
    assert changed.sum() > 100
    own = np.abs(frames[1:] - rendered[1:])[changed].mean()
    before = np.abs(frames[1:] - rendered[:-1])[changed].mean()
    assert own < 0.5 * before
    # meta/episodes spans: the third episode starts its own file at 0 s
    rows = pq.read_table(sorted((root / "meta/episodes").rglob("*.parquet"))[-1]).to_pylist()
    assert rows[-1][f"videos/{KEY}/from_timestamp"] == 0.0
    assert rows[-1][f"videos/{KEY}/to_timestamp"] == pytest.approx(len(episodes[2]) / task.fps)
    stats = json.loads((root / "meta/stats.json").read_text())[KEY]
    assert np.asarray(stats["mean"]).shape == (3, 1, 1) and 0 < np.asarray(stats["mean"]).min() < 1


def test_dipa_reads_back_what_lerobot_reads(tmp_path, spec):
    from lerobot.datasets import LeRobotDataset

    episodes = camera_dataset(tmp_path / "ds", spec, seeds=[0, 1, 2], commits=2)
    lerobot = LeRobotDataset("local/cameras", root=tmp_path / "ds")
    ours = np.concatenate(list(decoded(tmp_path / "ds").values()))
    theirs = np.stack([np.rint(lerobot[i][KEY].numpy().transpose(1, 2, 0) * 255) for i in range(len(lerobot))])
    np.testing.assert_array_equal(ours, theirs)
    assert frame_errors(ours, np.concatenate([ep.images[KEY] for ep in episodes])).mean() < MAX_MEAN_ABS_ERROR


def test_merge_copies_the_video_files_and_keeps_every_frame(tmp_path, spec):
    camera_dataset(tmp_path / "a", spec, seeds=[0, 1], commits=2)
    camera_dataset(tmp_path / "b", spec, seeds=[2])
    merge_datasets(tmp_path / "a", tmp_path / "b", tmp_path / "m")
    assert validate(tmp_path / "m") == []
    assert verify(tmp_path / "m").problems == []
    source = list(decoded(tmp_path / "a").values()) + list(decoded(tmp_path / "b").values())
    merged = decoded(tmp_path / "m")
    assert len(merged) == 3
    for want, got in zip(source, merged.values()):
        np.testing.assert_array_equal(got, want)  # copied, not re-encoded

    def digests(root):
        return sorted(hashlib.sha256(p.read_bytes()).hexdigest() for p in (root / "videos").rglob("*.mp4"))

    assert digests(tmp_path / "m") == sorted(digests(tmp_path / "a") + digests(tmp_path / "b"))


def test_merge_refuses_different_cameras(tmp_path, spec):
    camera_dataset(tmp_path / "a", spec, seeds=[0])
    with DipaDataset.create(tmp_path / "b", spec) as ds:
        ds.set_sigma(1, np.zeros(4), full_covariance=False, provenance={"source": "initial"})
        ds.append_episodes([make_episode(np.random.default_rng(0))])
    result = CliRunner().invoke(cli, ["dataset", "merge", str(tmp_path / "a"), str(tmp_path / "b"),
                                      "--out", str(tmp_path / "m")])
    assert result.exit_code == 2 and "cameras differs" in result.output
    assert not (tmp_path / "m").exists()


def test_drop_episodes_keeps_the_other_streams_and_deletes_unplayed_files(tmp_path, spec):
    root = tmp_path / "ds"
    camera_dataset(root, spec, seeds=[0, 1, 2], commits=3)
    before = decoded(root)
    with DipaDataset.open(root, write=True) as ds:
        ds.drop_episodes([1])
    after = decoded(root)
    assert validate(root) == [] and verify(root).problems == []
    np.testing.assert_array_equal(after[0], before[0])
    np.testing.assert_array_equal(after[1], before[2])
    assert layout.video_numbers(root, KEY) == [0, 2]


def test_episodes_without_the_cameras_frames_are_refused(tmp_path, spec):
    root = tmp_path / "ds"
    camera_dataset(root, spec, seeds=[0])
    digest = tree_digest(root)
    ep = make_episode(np.random.default_rng(3))
    with DipaDataset.open(root, write=True) as ds:
        with pytest.raises(Exception, match="no frames of the dataset's cameras"):
            ds.append_episodes([ep])
        ep.images = {KEY: np.zeros((len(ep), 48, 62, 3), np.uint8)}
        with pytest.raises(Exception, match="expected uint8"):
            ds.append_episodes([ep])
    assert tree_digest(root) == digest


def test_validate_and_verify_catch_damaged_video_files(tmp_path, spec):
    root = tmp_path / "ds"
    camera_dataset(root, spec, seeds=[0, 1], commits=2)
    path = root / layout.video_path(KEY, 1)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    assert any("truncated" in p and "file-001.mp4" in p for p in verify(root).problems)
    assert any("file-001.mp4" in p for p in validate(root))

    shutil.copy(root / layout.video_path(KEY, 0), path)  # another episode's file: too short
    assert any("lasts" in p for p in validate(root))
    path.unlink()
    path.symlink_to(root / layout.video_path(KEY, 0))
    result = CliRunner().invoke(cli, ["dataset", "validate", "--dataset", str(root)])
    assert result.exit_code == 2 and "symbolic link" in result.output


@pytest.mark.parametrize("key, shape", [("observation.images.../../meta", [48, 64, 3]),
                                        ("observation.images.overview", [48, 64, 4]),
                                        ("observation.images.overview", [480000, 64, 3])])
def test_a_hostile_video_feature_is_refused_on_open(tmp_path, spec, key, shape):
    root = tmp_path / "ds"
    camera_dataset(root, spec, seeds=[0])
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][key] = {**info["features"].pop("observation.images.overview"), "shape": shape}
    (root / "meta/info.json").write_text(json.dumps(info))
    result = CliRunner().invoke(cli, ["dataset", "validate", "--dataset", str(root)])
    assert result.exit_code == 2 and "video feature" in result.output, result.output


def test_a_span_pointing_elsewhere_is_reported(tmp_path, spec):
    root = tmp_path / "ds"
    camera_dataset(root, spec, seeds=[0])
    path = sorted((root / "meta/episodes").rglob("*.parquet"))[0]
    table = pq.read_table(path)
    column = f"videos/{KEY}/file_index"
    import pyarrow as pa

    table = table.set_column(table.schema.get_field_index(column), column, pa.array([-5], pa.int64()))
    pq.write_table(table, path)
    problems = validate(root)
    assert any("names no file" in p for p in problems)


def test_collect_records_cameras_and_refuses_changes(tmp_path):
    root = tmp_path / "ds"
    run = lambda *args: CliRunner().invoke(cli, ["collect", "--task", "reach", "--iter", "1", "--episodes", "2",  # noqa: E731
                                                 "--method", "bc", "--dataset", str(root), *args])
    for args, message in ((["--camera", "nosuch"], "no camera 'nosuch'; its cameras: overview"),
                          (["--camera", "overview", "--camera-size", "63x48"], "even sides"),
                          (["--camera", "overview", "--camera-size", "big"], "WIDTHxHEIGHT"),
                          (["--camera", "overview,overview"], "twice")):
        result = run(*args)
        assert result.exit_code == 2 and message in result.output, result.output
        assert not root.exists()
    result = run("--camera", "overview", "--camera-size", "64x48")
    assert result.exit_code == 0, result.output
    assert validate(root) == []
    digest = tree_digest(root)
    for args in ([], ["--camera", "overview", "--camera-size", "64x64"]):
        result = run(*args)
        assert result.exit_code == 2 and "records cameras overview at 64×48" in result.output
        assert tree_digest(root) == digest
    # a commit per episode, then the compaction of the data files: each video file stays
    assert run("--camera", "overview", "--camera-size", "64x48", "--seed", "1", "--commit-every", "0").exit_code == 0
    assert validate(root) == [] and verify(root).problems == []
    assert len(decoded(root)) == 4 and layout.video_numbers(root, KEY) == [0, 1, 2]
    assert len(list((root / "data").rglob("*.parquet"))) == 2


def test_collect_refuses_a_camera_dataset_whose_video_is_broken_before_recording(tmp_path):
    root = tmp_path / "ds"
    run = lambda: CliRunner().invoke(cli, ["collect", "--task", "reach", "--iter", "1", "--episodes", "1",  # noqa: E731
                                           "--method", "bc", "--dataset", str(root), "--camera", "overview",
                                           "--camera-size", "64x48"])
    assert run().exit_code == 0
    path = root / layout.video_path(KEY, 0)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    digest = tree_digest(root)
    result = run()
    lines = result.stderr.splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert "file-000.mp4" in lines[0] and "drop-episodes" in lines[0]
    assert tree_digest(root) == digest


def test_collect_with_h264_keeps_the_codec_and_refuses_another(tmp_path, capfd):
    from lerobot.datasets import LeRobotDataset

    from dipa_cli.cli.collect_cmd import collect
    from dipa_cli.dataset import video

    assert tuple(next(p for p in collect.params if p.name == "camera_codec").type.choices) == video.CODECS
    root = tmp_path / "ds"
    run = lambda *args: CliRunner().invoke(cli, ["collect", "--task", "reach", "--iter", "1", "--episodes", "2",  # noqa: E731
                                                 "--method", "bc", "--dataset", str(root), *args])
    result = run("--camera-codec", "h264")
    assert result.exit_code == 2 and "give --camera too" in result.output and not root.exists()
    result = run("--camera", "overview", "--camera-size", "64x48", "--camera-codec", "h264")
    assert result.exit_code == 0, result.output
    assert DipaDataset.open(root).camera_codec == "h264"
    info = CliRunner().invoke(cli, ["dataset", "info", "--dataset", str(root)]).output
    assert "observation.images.overview 64×48 (h264)" in info
    digest = tree_digest(root)
    result = run("--camera", "overview", "--camera-size", "64x48", "--camera-codec", "libsvtav1", "--seed", "1")
    assert result.exit_code == 2 and "encodes its cameras with h264" in result.output
    assert tree_digest(root) == digest
    assert run("--camera", "overview", "--camera-size", "64x48", "--seed", "1").exit_code == 0  # the dataset's codec
    assert validate(root) == [] and verify(root).problems == []
    feature = json.loads((root / "meta/info.json").read_text())["features"][KEY]
    assert feature["info"]["video.codec"] == "h264" and feature["info"]["video.g"] == 2
    import av

    for path in sorted((root / "videos").rglob("*.mp4")):
        with av.open(str(path)) as container:
            assert container.streams.video[0].codec_context.name == "h264"
    ours = np.concatenate(list(decoded(root).values()))
    lerobot = LeRobotDataset("local/cameras", root=root)
    theirs = np.stack([np.rint(lerobot[i][KEY].numpy().transpose(1, 2, 0) * 255) for i in range(len(lerobot))])
    np.testing.assert_array_equal(ours, theirs)
    # within the codec's tolerance of the renders
    _, episodes = rendered_episodes(2, size=(64, 48))
    rendered = [ep.images[KEY] for ep in episodes]
    # LeRobot's get_video_info (every first commit calls it) hands FFmpeg's log back to FFmpeg,
    # which then prints libx264's statistics on standard error; the encoding process keeps them out
    video.info(next((root / "videos").rglob("*.mp4")))
    capfd.readouterr()
    path, _ = video.encode(rendered, 10, tmp_path, "h264")
    assert "x264" not in capfd.readouterr().err
    segment = video.VideoSegment(path, len(rendered[0]) / 10, (len(rendered[0]) + len(rendered[1])) / 10)
    second = video.decode(segment, len(rendered[1]), 10, (48, 64, 3), "test")
    assert frame_errors(second, rendered[1]).max() < MAX_MEAN_ABS_ERROR


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores to compare against one")
@pytest.mark.parametrize("codec", video.CODECS)
def test_a_video_file_is_the_same_whatever_cores_the_encoder_may_use(tmp_path, codec):
    """x264 takes its number of threads from the cores the process may use unless told (as many
    as the frame's rows allow: 128 rows allow more than one), and writes a different stream for
    each; x265 writes a different one for each number of threads too."""
    frames = [synthetic_frames(24, seed, shape=(128, 128)) for seed in range(2)]
    allowed = os.sched_getaffinity(0)
    files = []
    try:
        for cores in (allowed, {min(allowed)}):  # the encoding process inherits the affinity
            os.sched_setaffinity(0, cores)
            folder = tmp_path / str(len(cores))
            folder.mkdir()
            path, _ = video.encode(frames, 10, folder, codec)
            files.append(path.read_bytes())
    finally:
        os.sched_setaffinity(0, allowed)
    assert files[0] == files[1]


def test_merge_refuses_datasets_of_different_camera_codecs(tmp_path, spec):
    from dipa_cli.rollout.collect import CameraStreams

    camera_dataset(tmp_path / "a", spec, seeds=[0])
    rng = np.random.default_rng(0)
    ep = make_episode(rng, length=20, seed=1)
    ep.images = {KEY: synthetic_frames(len(ep), 1)}
    with DipaDataset.create(tmp_path / "b", spec, cameras={"overview": (48, 64)}) as ds:
        ds.set_sigma(1, np.zeros(4), full_covariance=False, provenance={"source": "initial"})
        streams = CameraStreams(ds.video_keys, ds.fps, tmp_path, "h264")
        streams.add(ep)
        ds.append_episodes(streams.encoded([ep]))
        streams.close()
    result = CliRunner().invoke(cli, ["dataset", "merge", str(tmp_path / "a"), str(tmp_path / "b"),
                                      "--out", str(tmp_path / "m")])
    assert result.exit_code == 2 and "camera codec differs" in result.output, result.output
    assert not (tmp_path / "m").exists()


def test_the_encoding_process_reports_its_failures_in_one_line(tmp_path):
    from dipa_cli.dataset import video
    from dipa_cli.errors import DatasetError

    frames = synthetic_frames(6, 0)
    with video.BackgroundEncoder(10, tmp_path) as encoder:
        encoder.add(frames)
        path, stats = encoder.finish()  # a file, then the same process goes on with the next
        assert stats[0]["count"].tolist() == [6] and not list(tmp_path.glob("*.raw"))
        encoder.add(np.concatenate([frames, frames[..., :1]], axis=-1))  # four channels: not RGB
        with pytest.raises(DatasetError, match="video encoding failed: ") as failure:
            encoder.finish()
        assert "\n" not in str(failure.value)
        encoder.add(frames)
        again, _ = encoder.finish()
        assert again != path and video.probe(again, "test")[:2] == (64, 48)
        encoder.add(frames)
        encoder._process.kill()
        with pytest.raises(DatasetError, match="the encoding process ended"):
            encoder.finish()


def test_without_cameras_nothing_of_video_is_written(tmp_path):
    root = tmp_path / "ds"
    result = CliRunner().invoke(cli, ["collect", "--task", "reach", "--iter", "1", "--episodes", "1",
                                      "--method", "bc", "--dataset", str(root)])
    assert result.exit_code == 0, result.output
    info = json.loads((root / "meta/info.json").read_text())
    assert info["video_path"] is None and not any(f["dtype"] == "video" for f in info["features"].values())
    assert not (root / "videos").exists()


def test_the_soil_height_view_is_brighter_where_the_soil_is_higher():
    from dipa_cli.tasks.registry import load_task

    env = load_task("soil_flatten").make_env()
    env.reset(seed=0)
    frames = env.unwrapped.render_cameras(("height", "top"), 64, 64)
    env.close()
    grey = frames["height"][..., 0].astype(float)
    assert frames["height"].shape == (64, 64, 3) and np.array_equal(frames["height"][..., 0], frames["height"][..., 2])
    assert grey.max() - grey.min() > 50  # the pile stands out of the flat ground
    assert not np.array_equal(frames["top"], frames["height"])


def test_export_and_import_mcap_carry_the_camera_streams(tmp_path, spec):
    from mcap.reader import make_reader

    camera_dataset(tmp_path / "ds", spec, seeds=[0, 1])
    source = decoded(tmp_path / "ds")
    out = tmp_path / "rec.mcap"
    result = CliRunner().invoke(cli, ["export-mcap", "--dataset", str(tmp_path / "ds"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        images = [c for c in summary.channels.values() if c.topic == "/dipa/camera/overview"]
        assert len(images) == 1 and summary.schemas[images[0].schema_id].name == "foxglove.CompressedImage"
        messages = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/dipa/camera/overview"])]
    assert len(messages) == sum(len(f) for f in source.values())
    assert messages[0]["format"] == "png" and messages[0]["frame_id"] == "overview"

    result = CliRunner().invoke(cli, ["import-mcap", str(out), "--dataset", str(tmp_path / "back"), "--iter", "1"])
    assert result.exit_code == 0, result.output
    assert validate(tmp_path / "back") == []
    back = decoded(tmp_path / "back")
    for want, got in zip(source.values(), back.values()):
        assert frame_errors(got, want).max() < MAX_MEAN_ABS_ERROR  # one more encoding of the same frames

    # a recording read through a mapping: its image topic fills the camera of the dataset
    target = tmp_path / "target"
    with DipaDataset.create(target, spec, cameras={"overview": (48, 64)}) as ds:
        ds.set_sigma(1, np.zeros(4), full_covariance=False, provenance={"source": "initial"})
    mapping = {"encoding": "json", "state": {"topic": "/dipa/state", "field": "values"},
               "action": {"topic": "/dipa/action", "field": "values"}, "mode": {"topic": "/dipa/mode", "field": "mode"},
               "episode": {"topic": "/dipa/state", "field": "episode_index"}}
    for camera, code, message in (("front", 2, "records cameras overview, the recording's mapped image topics "
                                                "give cameras front"), ("overview", 0, "")):
        mapping["images"] = {camera: {"topic": "/dipa/camera/overview"}}
        (tmp_path / "map.json").write_text(json.dumps(mapping))
        result = CliRunner().invoke(cli, ["import-mcap", str(out), "--dataset", str(target), "--iter", "1",
                                          "--map", str(tmp_path / "map.json")])
        assert result.exit_code == code and message in result.output, result.output
    assert validate(target) == []
    for want, got in zip(source.values(), decoded(target).values()):
        assert frame_errors(got, want).max() < MAX_MEAN_ABS_ERROR


def test_import_mcap_refuses_images_of_another_size(tmp_path, spec):
    camera_dataset(tmp_path / "ds", spec, seeds=[0])
    out = tmp_path / "rec.mcap"
    assert CliRunner().invoke(cli, ["export-mcap", "--dataset", str(tmp_path / "ds"), "--out", str(out)]).exit_code == 0
    other = tmp_path / "other"
    with DipaDataset.create(other, spec, cameras={"overview": (32, 32)}) as ds:
        ds.set_sigma(1, np.zeros(4), full_covariance=False, provenance={"source": "initial"})
    digest = tree_digest(other)
    result = CliRunner().invoke(cli, ["import-mcap", str(out), "--dataset", str(other), "--iter", "1"])
    assert result.exit_code == 2 and "is 64×48, the dataset's camera is 32×32" in result.output
    assert tree_digest(other) == digest


CHILD = """
import sys
import numpy as np
sys.path.insert(0, {tests!r})
from conftest import MODES, kill_at_replace, make_episode
from test_cameras import KEY, synthetic_frames
from dipa_cli.dataset import DatasetSpec, DipaDataset

root, kill_at = sys.argv[1], int(sys.argv[2])
spec = DatasetSpec(task_name="toy", task_config={{}}, modes=MODES, cycle=[0, 1, 2, 3],
                   state_names=[f"s{{i}}" for i in range(7)], action_names=["dx", "dy", "dz", "dtheta"], fps=10)
ds = DipaDataset.create(root, spec, cameras={{"overview": (48, 64)}})
rng = np.random.default_rng(0)
def episode(i):
    ep = make_episode(rng, length=12, seed=i)
    ep.images = {{KEY: synthetic_frames(12, i)}}
    return ep
ds.append_episodes([episode(0), episode(1)])
print(ds.num_episodes, flush=True)
kill_at_replace(kill_at)
ds.append_episodes([episode(2), episode(3)])
print(ds.num_episodes, flush=True)
"""


@pytest.mark.slow
@pytest.mark.parametrize("kill_at_replace", [1, 4])
def test_a_writer_killed_inside_a_commit_with_video_leaves_a_valid_dataset(tmp_path, kill_at_replace):
    """Killed at the n-th ``os.replace`` of a commit holding a video file: the first lands its
    journal (killed there, the commit has not begun), the later ones apply it (killed there, the
    next reader finishes it) — files and manifest alike."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = tmp_path / "ds"
    script = CHILD.format(tests=str(Path(__file__).parent))
    proc = subprocess.run([sys.executable, "-c", script, str(root), str(kill_at_replace)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert proc.stdout.split()[0] == "2"
    assert validate(root) == [] and verify(root).problems == []
    frames = decoded(root)
    assert len(frames) == (2 if kill_at_replace == 1 else 4) and all(len(f) == 12 for f in frames.values())


@pytest.mark.parametrize("shape", [(120, 48, 64, 3), (12, 310, 320, 3), (6, 470, 64, 3)])
def test_image_statistics_are_lerobots_exactly_computed(shape):
    """Over LeRobot's sample of frames (downsampled above 300 px), per channel in [0, 1],
    (C, 1, 1): exact where LeRobot's quantiles are histogram approximations."""
    from lerobot.datasets.compute_stats import auto_downsample_height_width, get_feature_stats, sample_indices

    from dipa_cli.dataset.stats import image_episode_stats

    frames = np.random.default_rng(1).integers(0, 200, shape, dtype=np.uint8)
    ours = image_episode_stats(frames)
    sampled = np.stack([auto_downsample_height_width(frames[i].transpose(2, 0, 1))
                        for i in sample_indices(len(frames))])
    pixels = sampled.transpose(1, 0, 2, 3).reshape(3, -1).astype(np.float64) / 255
    exact = {"min": pixels.min(1), "max": pixels.max(1), "mean": pixels.mean(1), "std": pixels.std(1),
             **{name: np.quantile(pixels, q, axis=1) for name, q in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99))}}
    theirs = get_feature_stats(sampled, axis=(0, 2, 3), keepdims=True)
    for name, want in exact.items():
        assert ours[name].shape == (3, 1, 1)
        np.testing.assert_allclose(ours[name].ravel(), want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ours[name].ravel(), np.squeeze(theirs[name], 0).ravel() / 255, atol=2e-3)
    assert ours["count"].tolist() == [len(sampled)]


# Cameras with the other features of a dataset: environment state, takeover, upgrade, adopt ------

def test_a_camera_dataset_of_a_task_with_environment_state_decodes_and_validates(tmp_path):
    """pick_place splits its state: LeRobot reads robot state, scene state and frames side by
    side, the frames are the renders of the collected steps, and the video feature sits with
    dipa's features, before LeRobot's default ones."""
    from lerobot.datasets import LeRobotDataset

    from dipa_cli.methods import get_method
    from dipa_cli.operators.registry import load_operator
    from dipa_cli.rollout.collect import resolve_task
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode
    from dipa_cli.rollout.seeding import episode_seed

    root = tmp_path / "ds"
    result = CliRunner().invoke(cli, ["collect", "--task", "pick_place", "--iter", "1", "--episodes", "1",
                                      "--dataset", str(root), "--camera", "overview", "--camera-size", "64x48"])
    assert result.exit_code == 0, result.output
    assert validate(root) == [] and verify(root).problems == []
    features = list(json.loads((root / "meta/info.json").read_text())["features"])
    assert features.index(layout.ENVIRONMENT_STATE) < features.index(KEY) < features.index("timestamp")

    ds = DipaDataset.open(root)
    (ep,) = ds.episodes()
    robot, environment = len(ds.state_names) - len(ds.environment_state_names), len(ds.environment_state_names)
    assert robot > 0 and environment > 0
    lerobot = LeRobotDataset("local/pick-place-cameras", root=root)
    assert len(lerobot) == len(ep)
    items = [lerobot[i] for i in range(len(lerobot))]
    state = np.concatenate([np.stack([it[layout.STATE].numpy() for it in items]),
                            np.stack([it[layout.ENVIRONMENT_STATE].numpy() for it in items])], axis=1)
    order = [ds.state_names.index(n) for n in ds.state_names if n not in ds.environment_state_names] + \
        [ds.state_names.index(n) for n in ds.environment_state_names]
    np.testing.assert_array_equal(state, ep.state[:, order])
    frames = np.stack([np.rint(it[KEY].numpy().transpose(1, 2, 0) * 255) for it in items])
    np.testing.assert_array_equal(frames, ds.episode_frames(ep, KEY))

    # the same steps rendered again: the decoded frames are theirs within the codec's tolerance
    method = get_method("dipa")
    task = resolve_task("pick_place", {}, method)
    env, operator = task.make_env(), load_operator("scripted", task)
    operator.attach(env, iteration=1, sigma=np.zeros(len(task.action_names)))
    env_seed, rng = episode_seed(0, "collect", 1, 0)
    again = run_operator_episode(task, env, operator, seed=env_seed,
                                 disturbance=Disturbance(None, len(task.action_names)),
                                 rng=rng, iteration=1, cameras=("overview",), camera_size=(64, 48))
    env.close()
    np.testing.assert_array_equal(again.state, ep.state)
    assert frame_errors(frames, again.images[KEY]).max() < MAX_MEAN_ABS_ERROR


class ShiftedOperator:
    """A stand-in learned system: the scripted operator's mode and action, but for its first
    action, shifted past the takeover margin: the operator takes over, then hands back."""

    def __init__(self, operator):
        self.operator, self.calls = operator, 0

    def decide_mode(self, state, mode, constrained=True):
        return self.operator.next_mode(state, mode)

    def manual_action(self, state, mode):
        self.calls += 1
        return self.operator.manual_action(state, mode) + np.float32(0.3 if self.calls == 1 else 0.0)


def test_takeover_episodes_record_their_camera_frames(tmp_path):
    from dipa_cli.methods import Takeover
    from dipa_cli.operators.registry import load_operator
    from dipa_cli.rollout.episode import Disturbance
    from dipa_cli.rollout.takeover import run_takeover_episode
    from dipa_cli.tasks.registry import load_task

    task = load_task("reach")
    operator = load_operator("scripted", task)
    env = task.make_env()
    try:
        episodes = [run_takeover_episode(task, env, ShiftedOperator(operator), operator, Takeover(0.25, 3), seed=s,
                                         disturbance=Disturbance(None, 3), rng=np.random.default_rng(s), iteration=1,
                                         cameras=("overview",), camera_size=(64, 48)) for s in range(2)]
    finally:
        env.close()
    assert all(ep.intervention.any() and not ep.intervention.all() for ep in episodes)
    assert all(ep.images[KEY].shape == (len(ep), 48, 64, 3) for ep in episodes)
    root = tmp_path / "ds"
    spec = DatasetSpec.from_task(task, method="hg-dipa", takeover=True)
    with DipaDataset.create(root, spec, cameras={"overview": (48, 64)}) as ds:
        rendered = [ep.images[KEY] for ep in episodes]
        ds.append_episodes(episodes)
    assert validate(root) == [] and verify(root).problems == []
    ds = DipaDataset.open(root)
    assert ds.has_takeover and ds.video_keys == [KEY]
    for ep, frames in zip(ds.episodes(), rendered):
        assert ep.intervention is not None
        assert frame_errors(ds.episode_frames(ep, KEY), frames).max() < MAX_MEAN_ABS_ERROR


def test_upgrading_a_format_1_dataset_writes_nothing_of_video(tmp_path):
    """Format 1 datasets hold no camera streams; the upgrade keeps it so, and the upgraded
    dataset is one without cameras to every command (collect refuses a camera on it)."""
    from lerobot.datasets import LeRobotDataset

    from dipa_cli.convert.upgrade import upgrade
    from test_layout import FORMAT_1

    root = tmp_path / "old"
    shutil.copytree(FORMAT_1, root)
    old_features = list(json.loads((root / "meta/info.json").read_text())["features"])
    assert upgrade(root).from_version == 1
    assert validate(root) == [] and verify(root).problems == []
    info = json.loads((root / "meta/info.json").read_text())
    assert info["video_path"] is None and not any(f["dtype"] == "video" for f in info["features"].values())
    state_at = old_features.index(layout.STATE) + 1
    assert list(info["features"]) == old_features[:state_at] + [layout.ENVIRONMENT_STATE] + old_features[state_at:]
    assert not (root / "videos").exists()
    assert not any(rel.startswith("videos/") for rel in json.loads((root / "meta/manifest.json").read_text())["files"])
    episode_columns = pq.read_table(sorted((root / "meta/episodes").rglob("*.parquet"))[0]).column_names
    assert not any(c.startswith("videos/") for c in episode_columns)
    ds = DipaDataset.open(root)
    assert ds.video_keys == [] and ds.episodes()[0].videos == {}
    assert LeRobotDataset("local/upgraded", root=root).meta.video_keys == []
    digest = tree_digest(root)
    result = CliRunner().invoke(cli, ["collect", "--task", "pick_place", "--iter", "1", "--episodes", "1",
                                      "--dataset", str(root), "--camera", "overview", "--camera-size", "64x48",
                                      "--option", "pace=fast", "--option", "max_steps=150"])
    assert result.exit_code == 2 and "records no cameras" in result.output, result.output
    assert tree_digest(root) == digest


@pytest.mark.slow
def test_adopt_after_lerobots_edits_of_a_camera_dataset(tmp_path, spec):
    """LeRobot's delete_episodes, merge and remove_feature carry (or drop) the video files
    consistently; adopt reseals them with the data, and every kept episode plays its own frames."""
    edit = pytest.importorskip("lerobot.scripts.lerobot_edit_dataset")
    from lerobot.datasets import LeRobotDataset

    from dipa_cli.convert.adopt import adopt

    def run_edit(handler, operation, **paths):
        handler(edit.EditDatasetConfig(operation=operation, **{k: str(v) for k, v in paths.items()}))

    def assert_plays(root, originals):
        assert validate(root) == [] and verify(root).problems == []
        listed = json.loads((root / "meta/manifest.json").read_text())["files"]
        assert sorted(r for r in listed if r.startswith("videos/")) == \
            sorted(p.relative_to(root).as_posix() for p in (root / "videos").rglob("*.mp4"))
        got = decoded(root)
        assert len(got) == len(originals) == LeRobotDataset("local/adopted", root=root).num_episodes
        for frames, original in zip(got.values(), originals):
            assert frames.shape == original.shape
            assert frame_errors(frames, original).max() < MAX_MEAN_ABS_ERROR

    src, other = tmp_path / "src", tmp_path / "other"
    camera_dataset(src, spec, seeds=[0, 1, 2, 3], commits=2)
    camera_dataset(other, spec, seeds=[4, 5])
    ours, theirs = list(decoded(src).values()), list(decoded(other).values())

    short = tmp_path / "short"
    run_edit(edit.handle_delete_episodes, edit.DeleteEpisodesConfig(episode_indices=[1]), repo_id="local/src",
             root=src, new_repo_id="local/short", new_root=short)
    assert adopt(short, [src]).unmatched == []
    assert_plays(short, [ours[0], ours[2], ours[3]])

    merged = tmp_path / "merged"
    run_edit(edit.handle_merge, edit.MergeConfig(repo_ids=["local/src", "local/other"], roots=[str(src), str(other)]),
             repo_id="local/merged", new_root=merged)
    assert adopt(merged, [src, other]).unmatched == []
    assert_plays(merged, ours + theirs)

    plain = tmp_path / "plain"
    run_edit(edit.handle_remove_feature, edit.RemoveFeatureConfig(feature_names=[KEY]), repo_id="local/src",
             root=src, new_repo_id="local/plain", new_root=plain)
    adopt(plain, [src])
    assert validate(plain) == [] and verify(plain).problems == []
    assert DipaDataset.open(plain).video_keys == [] and not list(plain.rglob("*.mp4"))


def sizes_or_digests(root) -> dict[str, object]:
    """``tree_digest`` without reading files over 1 MiB (a sparse 5 GiB file among them): their
    size and modification time instead."""
    found = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != ".dipa.lock":
            st = p.stat()
            found[str(p.relative_to(root))] = ((st.st_size, st.st_mtime_ns) if st.st_size > 1 << 20
                                               else hashlib.sha256(p.read_bytes()).hexdigest())
    return found


def not_mp4(path):
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 40)


def sparse_5_gib(path):
    with open(path, "wb") as f:
        f.truncate(5 << 30)  # holes: no block of it is written, nor may any be read


@pytest.mark.parametrize("damage, says", [(not_mp4, "is not an MP4 video"),
                                          (sparse_5_gib, "refused unread")], ids=["not mp4", "sparse 5 GiB"])
@pytest.mark.parametrize("command", ["collect", "validate", "export-mcap"])
def test_a_video_file_that_is_not_one_is_refused_in_one_line_unread(tmp_path, damage, says, command):
    import time

    root = tmp_path / "ds"
    camera = ["--camera", "overview", "--camera-size", "64x48"]
    collect = ["collect", "--task", "reach", "--iter", "1", "--episodes", "1", "--method", "bc", "--dataset", str(root)]
    assert CliRunner().invoke(cli, collect + camera).exit_code == 0
    damage(root / layout.video_path(KEY, 0))
    args = {"collect": collect + camera, "validate": ["dataset", "validate", "--dataset", str(root)],
            "export-mcap": ["export-mcap", "--dataset", str(root), "--out", str(tmp_path / "out.mcap")]}[command]
    before = sizes_or_digests(root)
    started = time.monotonic()
    result = CliRunner().invoke(cli, args)
    assert time.monotonic() - started < 20
    lines = result.stderr.splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert says in lines[0] and "file-000.mp4" in lines[0], lines[0]
    assert sizes_or_digests(root) == before and not (tmp_path / "out.mcap").exists()
