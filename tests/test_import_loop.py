"""A LeRobot dataset with a camera, recorded by LeRobot's own writer, through DIPA's whole loop:
``import-lerobot --task`` / ``label-modes --task``, then train (which records the method),
update-disturbance, evaluate and collect --iter 2, typed as a user types them; the camera
feature and robot_type survive, and LeRobot decodes the result's frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate

lerobot_datasets = pytest.importorskip("lerobot.datasets")
LeRobotDataset = lerobot_datasets.LeRobotDataset

CAMERA = "observation.images.overview"
FRAMES, EPISODES, SIDE = 20, 2, 32


def write_source(root: Path, *, mode_column: bool = True, robot_type: str | None = "my_reacher") -> Path:
    """A plain LeRobot dataset of the reach task's layout, written by ``LeRobotDataset.create``:
    2 episodes of 20 frames, a 32×32 camera; the finger moves to the button by hand (mode 0),
    then presses (mode 1)."""
    from dipa_cli.tasks.registry import load_task

    task = load_task("reach")
    features = {"observation.state": {"dtype": "float32", "shape": (3,), "names": list(task.robot_state_names)},
                "observation.environment_state": {"dtype": "float32", "shape": (2,),
                                                  "names": list(task.environment_state_names)},
                "action": {"dtype": "float32", "shape": (3,), "names": list(task.action_names)},
                CAMERA: {"dtype": "video", "shape": (SIDE, SIDE, 3), "names": ["height", "width", "channels"]},
                "next.reward": {"dtype": "float32", "shape": (1,), "names": None}}
    if mode_column:
        features["mode"] = {"dtype": "int64", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("local/reach-camera", fps=task.fps, root=root, robot_type=robot_type,
                               features=features, use_videos=True)
    rng = np.random.default_rng(0)
    for _ in range(EPISODES):
        button = rng.uniform(-3, 3, 2).astype(np.float32)
        finger = np.array([0.0, 0.0, 4.0], np.float32)
        for t in range(FRAMES):
            pressing = t >= 14
            action = (np.array([0, 0, -1.0]) if pressing else
                      np.r_[np.clip(button - finger[:2], -1, 1) / 2, 0]).astype(np.float32)
            frame = {"observation.state": finger.copy(), "observation.environment_state": button,
                     "action": action, CAMERA: rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8),
                     "next.reward": np.array([float(pressing)], np.float32), "task": "press the button"}
            if mode_column:
                frame["mode"] = np.array([int(pressing)], np.int64)
            ds.add_frame(frame)
            finger = finger + action
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return write_source(tmp_path_factory.mktemp("lerobot") / "reach")


def dipa(*args) -> str:
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


def refused(*args) -> str:
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error: ") and result.output.count("\n") == 1, result.output
    return result.output


def test_an_imported_camera_dataset_runs_the_whole_loop(source, tmp_path):
    out = tmp_path / "reach"
    printed = dipa("dataset", "import-lerobot", source, "--out", out, "--task", "reach")
    assert f"imported {EPISODES} episodes, {EPISODES * FRAMES} frames" in printed
    assert f"for task reach, cameras {CAMERA}" in printed
    assert validate(out) == []
    ds = DipaDataset.open(out)
    assert (ds.task_name, ds.method, ds.video_keys) == ("reach", None, [CAMERA])
    frame = LeRobotDataset("local/imported", root=out)[FRAMES + 3][CAMERA]
    original = LeRobotDataset("local/reach-camera", root=source)[FRAMES + 3][CAMERA]
    np.testing.assert_array_equal(frame.numpy(), original.numpy())  # the stream carried as it is
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"][CAMERA]["dtype"] == "video" and info["robot_type"] == "my_reacher"
    assert [ep.mode[13:16].tolist() for ep in ds.episodes()] == [[0, 1, 1]] * EPISODES

    assert "records no method; choose one at its first training" in refused(
        "update-disturbance", "--dataset", out, "--iter", 1)
    dipa("train", "--dataset", out, "--iter", 1, "--method", "dipa", "--seeds", 1, "--epochs", 3,
         "--device", "cpu")
    assert DipaDataset.open(out).method == "dipa"
    assert "Σ_2" in dipa("update-disturbance", "--dataset", out, "--iter", 1)
    assert "success" in dipa("evaluate", "--dataset", out, "--iter", 1, "--test-episodes", 2, "--workers", 1)
    printed = dipa("collect", "--task", "reach", "--dataset", out, "--iter", 2, "--episodes", 1,
                   "--camera", "overview", "--camera-size", f"{SIDE}x{SIDE}")
    assert "iteration 2: 1 episode" in printed
    ds = DipaDataset.open(out)
    assert ds.iterations == [1, 2] and ds.num_episodes == EPISODES + 1 and validate(out) == []
    assert len(LeRobotDataset("local/imported", root=out)) == ds.num_frames


def test_a_dataset_imported_without_a_task_says_what_to_run(source, tmp_path):
    out = tmp_path / "plain"
    result = CliRunner().invoke(cli, ["dataset", "import-lerobot", str(source), "--out", str(out),
                                      "--mode", "0=reach:manual", "--mode", "1=press:auto"])
    assert result.exit_code == 0, result.output
    assert "not carried over: next.reward" in result.output
    assert json.loads((out / "meta/info.json").read_text())["features"][CAMERA]["dtype"] == "video"
    message = refused("train", "--dataset", out, "--iter", 1, "--method", "dipa")
    assert "records no task (it was imported without one)" in message
    assert f"dipa dataset import-lerobot {source} --out DIR --task NAME" in message


def test_a_task_s_modes_without_a_mode_column_are_labelled_by_label_modes(tmp_path):
    source = write_source(tmp_path / "reach", mode_column=False, robot_type=None)
    out = tmp_path / "reach-dipa"
    message = refused("dataset", "import-lerobot", source, "--out", out, "--task", "reach")
    assert "has no mode column and task reach has 2 modes" in message
    assert f"dipa dataset label-modes {source} --rules FILE --task reach --out {out}" in message
    message = refused("dataset", "import-lerobot", source, "--out", out, "--task", "reach", "--option", "max_steps=90")
    assert f"label-modes {source} --rules FILE --task reach --option max_steps=90 --out {out}" in message
    rules = tmp_path / "rules.toml"
    rules.write_text('[[modes]]\nname = "reach"\n[[modes]]\nname = "press"\n'
                     '[[modes.when]]\nrate = "finger.z"\nmax = -5.0\n')
    printed = dipa("dataset", "label-modes", source, "--rules", rules, "--task", "reach", "--out", out)
    assert f"{EPISODES} episodes, {EPISODES * FRAMES} frames labelled (reach 28, press 12)" in printed
    ds = DipaDataset.open(out)
    assert ds.task_name == "reach" and ds.video_keys == [CAMERA] and validate(out) == []
    assert json.loads((out / "meta/info.json").read_text())["robot_type"] == "dipa_reach"  # the source has none
    assert LeRobotDataset("local/labelled", root=out)[0][CAMERA].shape == (3, SIDE, SIDE)
    dipa("train", "--dataset", out, "--iter", 1, "--method", "dipa", "--seeds", 1, "--epochs", 2, "--device", "cpu")
    dipa("update-disturbance", "--dataset", out, "--iter", 1)
    dipa("collect", "--task", "reach", "--dataset", out, "--iter", 2, "--episodes", 1,
         "--camera", "overview", "--camera-size", f"{SIDE}x{SIDE}")
    assert DipaDataset.open(out).iterations == [1, 2]


def test_label_modes_keeps_the_camera_and_robot_type_of_a_declared_task(source, tmp_path):
    """Rules that declare the task (no --task): a dataset of the declared task, which trains and
    estimates Σ; it has no env, so evaluate says so in one line."""
    rules = tmp_path / "rules.toml"
    rules.write_text('[[modes]]\nname = "reach"\nmanual = true\ncolumn = 0\n'
                     '[[modes]]\nname = "press"\nmanual = false\ncolumn = 1\ndelta = { "delta.z" = -1.0 }\n')
    out = tmp_path / "declared"
    dipa("dataset", "label-modes", source, "--rules", rules, "--out", out)
    info = json.loads((out / "meta/info.json").read_text())
    assert info["robot_type"] == "my_reacher" and info["features"][CAMERA]["dtype"] == "video"
    dipa("train", "--dataset", out, "--iter", 1, "--method", "dipa", "--seeds", 1, "--epochs", 2, "--device", "cpu")
    dipa("update-disturbance", "--dataset", out, "--iter", 1)
    message = refused("evaluate", "--dataset", out, "--iter", 1, "--test-episodes", 1)
    assert "a declared task has no env to run" in message
    assert f"`dipa dataset label-modes {source.resolve()} --rules {rules} --task-file TASK_FILE --out DIR`" in message


def test_a_source_that_does_not_fit_the_task_is_refused_whole(source, tmp_path):
    out = tmp_path / "x"
    assert "task pick_place's" in refused("dataset", "import-lerobot", source, "--out", out, "--task", "pick_place")
    assert "task reach has no mode 'grasp'" in refused("dataset", "import-lerobot", source, "--out", out,
                                                       "--task", "reach", "--mode", "0=grasp:manual")
    assert not out.exists()


def test_every_dataset_dipa_writes_records_its_robot_type(tmp_path):
    dipa("collect", "--task", "reach", "--iter", 1, "--episodes", 1, "--dataset", tmp_path / "sim")
    assert json.loads((tmp_path / "sim/meta/info.json").read_text())["robot_type"] == "dipa_reach"
    assert "robot     dipa_reach" in dipa("dataset", "info", "--dataset", tmp_path / "sim").splitlines()
    from dipa_cli.rollout.task_file import read_task_file
    from dipa_cli.tasks.registry import load_task

    task_file = Path(__file__).resolve().parents[1] / "plugins" / "lerobot_robot_dipa_sim" / "sim_arm.toml"
    name, options = read_task_file(task_file)
    assert load_task(name, **options).robot_type == "dipa_sim_arm"  # the robot's LeRobot type


def test_a_camera_in_a_codec_dipa_does_not_write_is_encoded_again(source, tmp_path):
    import shutil

    other = tmp_path / "mpeg4"
    shutil.copytree(source, other)
    info = json.loads((other / "meta/info.json").read_text())
    info["features"][CAMERA]["info"]["video.codec"] = "mpeg4"  # as LeRobot records a codec dipa does not write
    (other / "meta/info.json").write_text(json.dumps(info))
    out = tmp_path / "reencoded"
    dipa("dataset", "import-lerobot", other, "--out", out, "--task", "reach")
    assert validate(out) == []
    copied = sorted(p.read_bytes() for p in (source / "videos").rglob("*.mp4"))
    assert sorted(p.read_bytes() for p in (out / "videos").rglob("*.mp4")) != copied
    ds = DipaDataset.open(out)
    assert ds.camera_codec == "libsvtav1"
    assert ds.episode_frames(ds.episodes()[1], CAMERA).shape == (FRAMES, SIDE, SIDE, 3)
    assert LeRobotDataset("local/reencoded", root=out)[2 * FRAMES - 1][CAMERA].shape == (3, SIDE, SIDE)


def test_a_robot_s_recording_imported_for_its_task_file_trains(tmp_path):
    """A recording of the simulated arm (its task file: a lerobot_robot task) imported with
    --task-file: robot_type the robot's LeRobot type, the task file's task, and the loop's steps."""
    task_file = Path(__file__).resolve().parents[1] / "plugins" / "lerobot_robot_dipa_sim" / "sim_arm.toml"
    names = ["x.pos", "y.pos", "z.pos"]
    features = {"observation.state": {"dtype": "float32", "shape": (3,), "names": names},
                "action": {"dtype": "float32", "shape": (3,), "names": names},
                "mode": {"dtype": "int64", "shape": (1,), "names": None}}
    source = tmp_path / "arm"
    recording = LeRobotDataset.create("local/arm", fps=10, root=source, features=features, use_videos=False)
    for _ in range(EPISODES):
        position = np.array([0.0, 0.0, 8.0], np.float32)
        for t in range(FRAMES):
            action = np.array([0.5, 0.3, 0.0] if t < 10 else [0.0, 0.0, -0.75], np.float32)
            recording.add_frame({"observation.state": position.copy(), "action": action, "task": "press",
                                 "mode": np.array([int(t >= 10)], np.int64)})
            position = position + action
        recording.save_episode()
    recording.finalize()
    out = tmp_path / "arm-dipa"
    dipa("dataset", "import-lerobot", source, "--out", out, "--task-file", task_file)
    ds = DipaDataset.open(out)
    assert ds.task_name == "lerobot_robot" and ds.task_config["robot"]["type"] == "dipa_sim_arm"
    assert json.loads((out / "meta/info.json").read_text())["robot_type"] == "dipa_sim_arm"
    dipa("train", "--dataset", out, "--iter", 1, "--method", "dipa", "--seeds", 1, "--epochs", 2, "--device", "cpu")
    dipa("update-disturbance", "--dataset", out, "--iter", 1)
    assert DipaDataset.open(out).sigma(2) is not None


def test_an_mcap_round_trip_keeps_the_robot_type(tmp_path):
    import dataclasses

    from dipa_cli.dataset import DatasetSpec, Episode
    from dipa_cli.tasks.registry import load_task

    spec = dataclasses.replace(DatasetSpec.from_task(load_task("reach"), method="dipa"), robot_type="my_reacher")
    mode = (np.arange(12) >= 8).astype(np.int64)
    with DipaDataset.create(tmp_path / "ds", spec) as ds:
        ds.append_episodes([Episode(state=np.zeros((12, 5)), action=np.zeros((12, 3)),
                                    disturbance=np.zeros((12, 3)), mode=mode, iteration=1)])
    dipa("export-mcap", "--dataset", tmp_path / "ds", "--out", tmp_path / "rec.mcap")
    dipa("import-mcap", tmp_path / "rec.mcap", "--dataset", tmp_path / "copy", "--iter", 1)
    assert json.loads((tmp_path / "copy/meta/info.json").read_text())["robot_type"] == "my_reacher"
