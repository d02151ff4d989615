"""The simulated arm behind LeRobot's Robot API (``--robot.type=dipa_sim_arm``, the
``lerobot_robot_dipa_sim`` plugin): dipa's loop drives it through its task file, LeRobot's
``lerobot-rollout`` runs the exported DIPA policy on it, and LeRobot's keyboard teleoperator
drives it in ``dipa collect``, ``lerobot-teleoperate`` and ``lerobot-record`` (under Xvfb)."""

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import virtual_display
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset

TASK_FILE = Path(__file__).resolve().parents[1] / "plugins" / "lerobot_robot_dipa_sim" / "sim_arm.toml"
BIN = Path(sys.executable).parent


def dipa(*args, code=0):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == code, result.output
    return result.output


def sim_arm(**options):
    from lerobot.robots import make_robot_from_config

    from dipa_cli.robots.config_sim_arm import SimArmConfig

    return make_robot_from_config(SimArmConfig(id="test", calibration_dir=Path("calibration"), **options))


def test_the_sim_arm_is_a_lerobot_robot(tmp_path, monkeypatch):
    from lerobot.robots import Robot

    monkeypatch.chdir(tmp_path)
    arm = sim_arm(camera=True, camera_width=32, camera_height=24)
    assert isinstance(arm, Robot) and arm.is_calibrated and not arm.is_connected
    assert arm.observation_features == {"x.pos": float, "y.pos": float, "z.pos": float, "overview": (24, 32, 3)}
    assert arm.action_features == {"x.pos": float, "y.pos": float, "z.pos": float}
    arm.connect()
    arm.calibrate()  # nothing to calibrate
    first = arm.get_observation()
    assert [first[k] for k in ("x.pos", "y.pos", "z.pos")] == pytest.approx([0, 0, 8], abs=1e-9)
    assert first["overview"].shape == (24, 32, 3) and first["overview"].dtype == np.uint8
    sent = arm.send_action({"x.pos": 2.0, "y.pos": -30.0})  # y beyond the workspace; z held
    assert sent == pytest.approx({"x.pos": 2.0, "y.pos": -10.0, "z.pos": 8.0})
    for _ in range(5):
        arm.send_action({"x.pos": 2.0, "y.pos": -30.0})
    here = arm.get_observation()
    assert [here[k] for k in ("x.pos", "y.pos", "z.pos")] == pytest.approx([2, -10, 8], abs=0.05)
    assert not np.array_equal(here["overview"], first["overview"])  # the camera sees it move
    arm.send_action({"delta_x": 1.0, "delta_z": -1.0})  # keyboard_ee's keys: ee_step cm each
    for _ in range(5):
        arm.send_action({})
    here = arm.get_observation()
    assert [here["x.pos"], here["z.pos"]] == pytest.approx([3, 7], abs=0.05)
    with pytest.raises(ValueError, match="not a finite number"):
        arm.send_action({"x.pos": float("nan")})
    arm.disconnect()
    assert not arm.is_connected
    assert sim_arm(action_space="ee_delta").action_features == {"delta_x": float, "delta_y": float, "delta_z": float}


@pytest.fixture
def driver(install_plugin):
    install_plugin("zz_sim_driver", {"dipa.operators": {"zz-sim-driver": "sim_arm_driver:SimArmDriver"}})


@pytest.fixture
def trained_arm(driver, tmp_path, monkeypatch):
    """A DIPA dataset of the simulated arm, collected through its task file, trained."""
    import dipa_cli.robots.config_sim_arm  # noqa: F401 - what the plugin distribution registers

    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(tmp_path / "calibration"))
    root = tmp_path / "arm"
    out = dipa("collect", "--task-file", TASK_FILE, "--iter", 1, "--episodes", 6, "--dataset", root,
               "--operator", "zz-sim-driver")
    assert "success 6/6" in out
    ds = DipaDataset.open(root)
    assert ds.task_name == "lerobot_robot" and ds.task_config["robot"]["type"] == "dipa_sim_arm"
    for ep in ds.iter_episodes():
        switch = int(np.flatnonzero(ep.mode)[0])
        np.testing.assert_allclose(ep.state[switch, :2], [5, 3], atol=0.35)  # the arm went where it was sent
        assert ep.success and ep.state[-1, 2] < 2.0  # pressed: the automatic mode lowered it
    dipa("train", "--dataset", root, "--iter", 1, "--seeds", 1, "--epochs", 300, "--hidden", "32,32")
    return root


@pytest.mark.slow
def test_lerobot_rollout_runs_the_exported_dipa_policy_on_the_sim_arm(trained_arm, tmp_path, lerobot_plugins):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dipa("evaluate", "--dataset", trained_arm, "--iter", 1, "--test-episodes", 2, "--stall-steps", 0)
    dipa_success = json.loads((trained_arm / "dipa/evaluations/iter-001_stall-0/metrics.json").read_text())
    policy_dir = tmp_path / "policy"
    dipa("export-policy", "--dataset", trained_arm, "--iter", 1, "--out", policy_dir)
    config = json.loads((policy_dir / "config.json").read_text())
    assert config["robot_targets"] is True and config["action_feature_names"] == ["x.pos", "y.pos", "z.pos"]

    recorded = tmp_path / "rollout"
    env = {**lerobot_plugins, "HF_LEROBOT_CALIBRATION": str(tmp_path / "calibration")}
    done = subprocess.run([str(BIN / "lerobot-rollout"), "--strategy.type=episodic", f"--policy.path={policy_dir}",
                           "--robot.type=dipa_sim_arm", "--robot.id=sim_arm", "--fps=10",
                           "--dataset.repo_id=local/rollout_sim_arm", f"--dataset.root={recorded}",
                           "--dataset.num_episodes=1", "--dataset.episode_time_s=4", "--dataset.reset_time_s=0",
                           "--dataset.single_task=press the button", "--dataset.push_to_hub=false",
                           "--play_sounds=false"], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    ds = LeRobotDataset("local/rollout_sim_arm", root=recorded)
    states = np.stack([ds[i]["observation.state"].numpy() for i in range(len(ds))])
    actions = np.stack([ds[i]["action"].numpy() for i in range(len(ds))])
    assert len(ds) >= 20

    # the recorded actions are the dipa policy's, step for step, from the recorded observations
    import torch

    from test_lerobot_dipa_policy import load

    policy = load(policy_dir)
    policy.reset()
    replayed = np.concatenate([policy.select_action({"observation.state": torch.from_numpy(s[None])}).numpy()
                               for s in states])
    np.testing.assert_allclose(replayed, actions, atol=1e-5)
    assert dipa_success["success_rate"] == 1.0
    assert policy._modes[0] == 1 and states[-1, 2] < 1.5  # in lerobot-rollout too it switched and pressed
    # targets are where the arm is plus at most max_step (1 cm), within the workspace
    assert np.all(np.abs(actions - states) <= 1.0 + 1e-5)
    assert np.all(actions[:, 2] >= 0) and np.all(np.abs(actions[:, :2]) <= 10)


# The keyboard, under a virtual X display ---------------------------------------------------

def needs_x(test):
    for program, package in (("Xvfb", "xvfb"), ("xdotool", "xdotool")):
        test = pytest.mark.skipif(shutil.which(program) is None,
                                  reason=f"needs {program} (Debian: apt-get install {package})")(test)
    return pytest.mark.skipif(importlib.util.find_spec("pynput") is None,
                              reason="LeRobot's keyboard needs pynput (lerobot[pynput-dep])")(test)


@pytest.fixture
def display():
    with virtual_display("640x480x24") as name:
        yield name


def keys(display, *args):
    subprocess.run(["xdotool", *args], env={**os.environ, "DISPLAY": display}, check=True, timeout=30)


def hold(display, key, seconds):
    keys(display, "keydown", key)
    time.sleep(seconds)
    keys(display, "keyup", key)


def start(command, env, ready, log: Path):
    """``command`` in the background, once its output shows ``ready`` (text) or ``ready()`` holds."""
    stream = log.open("w")
    process = subprocess.Popen(command, stdout=stream, stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + 300
    while not (ready() if callable(ready) else ready in log.read_text()):
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"{command[0]} did not start: {log.read_text()[-2000:]}")
        time.sleep(0.2)
    return process


@pytest.mark.slow
@needs_x
def test_lerobot_s_keyboard_drives_the_sim_arm_in_dipa_collect(display, tmp_path, lerobot_plugins):
    task_file = tmp_path / "sim_arm.toml"  # paced: a person's key presses last many steps
    task_file.write_text(TASK_FILE.read_text().replace("realtime = false", "realtime = true")
                         .replace("max_steps = 80", "max_steps = 300"))
    env = {**lerobot_plugins, "DISPLAY": display, "HF_LEROBOT_CALIBRATION": str(tmp_path / "calibration")}
    root = tmp_path / "keyboard"
    command = [str(BIN / "dipa"), "collect", "--task-file", str(task_file), "--iter", "1", "--episodes", "1",
               "--dataset", str(root), "--operator", "lerobot-teleop", "--teleop.type=keyboard_ee",
               "--events.type=keyboard", "--operator-option", "switch=n", "--operator-option", "stop=q",
               "--operator-option", "end=e", "--operator-option", "absolute=false", "--operator-option",
               'keys={"x.pos": "delta_x", "y.pos": "delta_y", "z.pos": "delta_z"}']
    # LeRobot makes a device's calibration folder as it makes the device, just before connecting it
    events_made = (tmp_path / "calibration" / "teleoperators" / "keyboard").is_dir
    process = start(command, env, events_made, tmp_path / "collect.log")
    time.sleep(2.0)
    hold(display, "Left", 0.6)   # keyboard_ee: left is +x
    hold(display, "Down", 0.4)   # down is +y
    # LeRobot's keyboard reports the keys held when it is read: a press must outlast a step (0.1 s)
    hold(display, "n", 0.3)      # the automatic press
    time.sleep(1.5)
    hold(display, "e", 0.3)      # end the episode, kept
    assert process.wait(timeout=120) == 0, (tmp_path / "collect.log").read_text()[-3000:]
    ds = DipaDataset.open(root)
    (episode,) = list(ds.iter_episodes())
    assert episode.operator_kind == "lerobot-teleop"
    assert episode.state[-1, 0] >= 2.0 and episode.state[-1, 1] >= 1.0  # the held keys moved it
    assert 1 in episode.mode.tolist()  # n switched to the press
    assert episode.state[-1, 2] < 8.0 - 2.0  # which lowered it


@pytest.mark.slow
@needs_x
def test_lerobot_teleoperate_and_lerobot_record_drive_the_sim_arm(display, tmp_path, lerobot_plugins):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    env = {**lerobot_plugins, "DISPLAY": display, "HF_LEROBOT_CALIBRATION": str(tmp_path / "calibration")}
    # lerobot-teleoperate shows nothing of the arm without a viewer: it runs its loop on it, keys held
    process = start([str(BIN / "lerobot-teleoperate"), "--robot.type=dipa_sim_arm", "--robot.id=sim_arm",
                     "--teleop.type=keyboard_ee", "--fps=10", "--teleop_time_s=3", "--display_data=false"],
                    env, "Teleop loop time", tmp_path / "teleoperate.log")
    hold(display, "Left", 0.5)
    assert process.wait(timeout=120) == 0, (tmp_path / "teleoperate.log").read_text()[-3000:]
    assert "Keyboard teleoperation is unavailable" not in (tmp_path / "teleoperate.log").read_text()

    recorded = tmp_path / "recorded"
    command = [str(BIN / "lerobot-record"), "--robot.type=dipa_sim_arm", "--robot.id=sim_arm",
               "--robot.action_space=ee_delta", "--teleop.type=keyboard_ee", "--dataset.repo_id=local/sim_arm",
               f"--dataset.root={recorded}", "--dataset.num_episodes=1", "--dataset.episode_time_s=5",
               "--dataset.reset_time_s=0", "--dataset.single_task=move", "--dataset.push_to_hub=false",
               "--dataset.fps=10", "--display_data=false", "--play_sounds=false"]
    process = start(command, env, "Recording episode", tmp_path / "record.log")
    time.sleep(1.0)
    hold(display, "Down", 1.0)  # +y (lerobot-record's own listener takes left, right and escape)
    assert process.wait(timeout=300) == 0, (tmp_path / "record.log").read_text()[-3000:]
    ds = LeRobotDataset("local/sim_arm", root=recorded)
    y = np.array([ds[i]["observation.state"][1].item() for i in range(len(ds))])
    delta_y = np.array([ds[i]["action"][1].item() for i in range(len(ds))])
    assert ds.meta.robot_type == "dipa_sim_arm"
    assert ds.meta.features["action"]["names"] == ["delta_x", "delta_y", "delta_z"]
    assert np.any(delta_y == 1.0) and y[-1] - y[0] >= 2.0  # the held key moved the arm


def test_the_keys_lerobot_s_keyboard_end_effector_teleoperator_gives(tmp_path):
    """Its ``action_features`` are a dataset feature (dtype, shape, names), not a dict of keys."""
    from lerobot.teleoperators.keyboard import KeyboardEndEffectorTeleop, KeyboardEndEffectorTeleopConfig

    from dipa_cli.operators.lerobot_teleop import _given

    keyboard = KeyboardEndEffectorTeleop(KeyboardEndEffectorTeleopConfig(calibration_dir=tmp_path))
    assert _given(keyboard.action_features) == ["delta_x", "delta_y", "delta_z", "gripper"]
    assert _given({"x.pos": float, "names": float}) == ["x.pos", "names"]
