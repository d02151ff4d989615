"""A LeRobot robot and teleoperator (test doubles subclassing LeRobot 0.6.1's ``Robot`` and
``Teleoperator``, installed as LeRobot plugins) through a task file: collect, train,
update-disturbance, collect again under Σ_2, evaluate; the disturbance bound and the stop key."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("lerobot.robots")

from dipa_cli.cli import cli  # noqa: E402
from dipa_cli.dataset import DipaDataset  # noqa: E402
from dipa_cli.dataset.validate import validate  # noqa: E402

TASK_FILE = """\
task = "lerobot_robot"
title = "press the target"
fps = 10
max_steps = 40
realtime = false
cycle = ["reach", "press"]

[robot]
type = "dipa_point"
id = "{robot_id}"
calibration_dir = "{calibration}"
seed = 3

[home]
"x.pos" = 0.0
"y.pos" = 0.0
"z.pos" = 5.0

[state]
robot = ["x.pos", "y.pos", "z.pos"]
environment = ["target.x", "target.y"]

[action]
names = ["x.pos", "y.pos", "z.pos"]
units = ["cm", "cm", "cm"]
max_step = 1.0

[limits]
low = [-10, -10, 0]
high = [10, 10, 6]
disturbance_fraction = 0.02

[policy]
action_inputs = ["x.pos", "y.pos", "target.x", "target.y"]

[[modes]]
name = "reach"
manual = true

[[modes]]
name = "press"
manual = false
target = {{ "z.pos" = 0.0 }}

[[success]]
name = "z.pos"
max = 0.5

[[success]]
name = "x.pos"
near = "target.x"
within = 1.0

[[success]]
name = "y.pos"
near = "target.y"
within = 1.0
"""


def dipa(*args, code=0):
    result = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    assert result.exit_code == code, result.output
    return result.output


CALIBRATION = "calibration"
"""The doubles' calibration folder (LeRobot makes one for every device), relative: in the test's folder."""


@pytest.fixture
def arm(install_plugin, tmp_path, monkeypatch):
    """The task file of the point robot, in the test's folder, which is the working folder."""
    install_plugin("lerobot_robot_dipa_point")
    install_plugin("lerobot_teleoperator_dipa_leader")
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "point.toml"
    path.write_text(TASK_FILE.format(robot_id="p1", calibration=CALIBRATION))
    return path


def teleop(*extra):
    return ["--operator", "lerobot-teleop", "--teleop.type=dipa_leader", "--teleop.follow=p1",
            f"--teleop.calibration_dir={CALIBRATION}", "--operator-option", "switch=button",
            "--operator-option", "stop=stop", *extra]


@pytest.mark.slow
def test_the_loop_runs_on_a_lerobot_robot_through_a_task_file(arm, tmp_path):
    from lerobot_robot_dipa_point import ROBOTS

    root = tmp_path / "arm"
    out = dipa("collect", "--task-file", arm, "--iter", 1, "--episodes", 6, "--dataset", root, *teleop())
    assert "success 6/6" in out
    assert not ROBOTS["p1"].is_connected  # the collection disconnected it
    assert validate(root) == []
    ds = DipaDataset.open(root)
    assert ds.task_name == "lerobot_robot" and ds.task_config["robot"]["type"] == "dipa_point"
    assert {e["operator"]["kind"] for e in ds.episodes_meta} == {"lerobot-teleop"}
    for ep in ds.iter_episodes():
        switch = int(np.flatnonzero(ep.mode)[0])  # the button was pressed over the target
        assert np.all(np.abs(ep.state[switch, :2] - ep.state[switch, 3:5]) < 0.5)
        np.testing.assert_allclose(ep.action[switch:, 2], -1.0)  # the automatic press, 1 cm per step

    dipa("train", "--dataset", root, "--iter", 1, "--seeds", 1, "--epochs", 200, "--hidden", "16")
    dipa("update-disturbance", "--dataset", root, "--iter", 1)
    sigma = np.asarray(DipaDataset.open(root).sigma(2))
    assert np.all(sigma > 0)

    dipa("collect", "--task-file", arm, "--iter", 2, "--episodes", 3, "--dataset", root, *teleop())
    ds = DipaDataset.open(root)
    eps = np.concatenate([ep.disturbance for ep in ds.iter_episodes(iterations=[2])])
    bound = 0.02 * np.array([20, 20, 6])
    assert np.any(eps != 0) and np.all(np.abs(eps) <= bound + 1e-6)  # never beyond the stated share

    dipa("train", "--dataset", root, "--iter", 2, "--seeds", 1, "--epochs", 200, "--hidden", "16")
    dipa("evaluate", "--dataset", root, "--iter", 2, "--test-episodes", 2)
    metrics = json.loads((root / "dipa/evaluations/iter-002/metrics.json").read_text())
    assert metrics["episodes"] == 2 and metrics["task"] == "lerobot_robot"
    assert all(r["disagreement_steps"] is None for r in metrics["per_episode"])  # no judge on a robot
    assert not ROBOTS["p1"].is_connected


def test_the_stop_key_keeps_the_completed_episodes_and_disconnects(arm, tmp_path):
    from lerobot_robot_dipa_point import ROBOTS

    root = tmp_path / "arm"
    dipa("collect", "--task-file", arm, "--iter", 1, "--episodes", 10, "--dataset", root,
         *teleop("--teleop.stop_after=40"))
    ds = DipaDataset.open(root)
    assert 1 <= len(ds.episodes_meta) < 10
    assert sum(len(ep) for ep in ds.iter_episodes()) < 40  # the episode the stop cut short is not kept
    assert all(e["success"] for e in ds.episodes_meta)
    assert not ROBOTS["p1"].is_connected
    assert validate(root) == []


def test_every_target_sent_stays_within_the_limits(arm, tmp_path):
    from lerobot_robot_dipa_point import ROBOTS

    # a leader five times faster than the task's max_step
    dipa("collect", "--task-file", arm, "--iter", 1, "--episodes", 2, "--dataset", tmp_path / "arm",
         *teleop("--teleop.speed=5"))
    sent = np.array([[a["x.pos"], a["y.pos"], a["z.pos"]] for a in ROBOTS["p1"].sent])
    assert np.all(sent >= [-10, -10, 0]) and np.all(sent <= [10, 10, 6])
    assert np.all(np.abs(np.diff(sent, axis=0)) <= 1.0 + 1e-9)  # at most max_step per step, homing included
    recorded = np.concatenate([ep.action for ep in DipaDataset.open(tmp_path / "arm").iter_episodes()])
    assert np.abs(recorded).max() == pytest.approx(1.0)  # the clean action recorded is the one that ran


@pytest.mark.parametrize("change, message", [
    (("max_step = 1.0", ""), "action.max_step is required"),
    (('type = "dipa_point"', 'type = "no_such_robot"'), "no LeRobot robot of type 'no_such_robot'"),
    (('environment = ["target.x", "target.y"]', 'environment = ["target.x", "target.y", "w"]'),
     "observes no number 'w'"),
    (('cycle = ["reach", "press"]', 'cycle = ["reach", "lift"]'), "cycle must name each of some modes"),
    (("disturbance_fraction = 0.02", "disturbance_fraction = 2"), "disturbance_fraction must be from 0 to 1"),
    (('task = "lerobot_robot"', ""), "must name its task backend"),
    (('fps = 10', 'fps = [10'), "is not valid TOML"),
    (("seed = 3", "seed = nan"), "robot.seed must be a finite number"),
])
def test_a_bad_task_file_is_one_line_and_writes_nothing(arm, tmp_path, change, message):
    arm.write_text(arm.read_text().replace(*change))
    result = CliRunner().invoke(cli, ["collect", "--task-file", str(arm), "--iter", "1", "--dataset",
                                      str(tmp_path / "arm"), *teleop()])
    assert result.exit_code == 2 and message in result.output, result.output
    assert result.output.count("\n") == 1 and not (tmp_path / "arm").exists()


def test_unknown_device_arguments_are_refused(arm, tmp_path):
    out = dipa("collect", "--task-file", arm, "--iter", 1, "--dataset", tmp_path / "arm", *teleop(), "--robot.x=1",
               code=2)
    assert "no such option or argument: --robot.x=1" in out


def test_the_examples_of_docs_robots_md_are_valid(tmp_path):
    import re
    import tomllib
    from pathlib import Path

    from dipa_cli.tasks import load_task

    text = (Path(__file__).parent.parent / "docs/robots.md").read_text()
    task_file, rules = re.findall(r"```toml\n(.*?)```", text, re.S)[:2]
    options = tomllib.loads(task_file)
    task = load_task(options.pop("task"), **options)
    assert [m.name for m in task.modes] == ["reach", "grasp", "lift", "place", "release"]
    assert task.disturbance_bound is not None and task.single_env
    state = np.array([0, -95, 95, 65, 0, 10], np.float32)
    np.testing.assert_allclose(task.auto_action(2, state), [0, 3, -3, 0, 0, 0])  # lift, at most max_step
    np.testing.assert_allclose(task.auto_action(4, state), [0, 0, 0, 0, 0, 5])  # release, toward 40 %
    assert not task.succeeded(state) and task.succeeded(np.array([45, -60, 60, 65, 0, 40], np.float32))
    assert tomllib.loads(rules)["cycle"] == ["move", "grasp", "carry"]


def test_a_held_switch_advances_once_and_the_events_device_stops(arm):
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.task_file import read_task_file
    from dipa_cli.tasks import load_task
    from lerobot_robot_dipa_point import ROBOTS

    name, options = read_task_file(arm)
    task = load_task(name, **options)
    env = task.make_env()
    leader = {"type": "dipa_leader", "follow": "p1", "calibration_dir": CALIBRATION}
    operator = load_operator("lerobot-teleop", task, teleop=leader, switch="button", stop="stop",
                             events={**leader, "stop_after": 3})
    operator.attach(env, iteration=1, sigma=np.zeros(3))
    try:
        state, _ = env.reset(seed=0)
        ROBOTS["p1"].target = ROBOTS["p1"].position[:2].copy()  # over the target: the button is held
        assert operator.next_mode(state, 0) == 1
        assert operator.next_mode(state, 1) == 1  # still held: no second advance
        assert not operator.done()
        operator.next_mode(state, 1)  # the events device's third read presses stop
        assert operator.done() and operator.discarded() and operator.stopped()
    finally:
        operator.close()
        env.close()
    assert not ROBOTS["p1"].is_connected


def test_a_delta_device_gives_scaled_changes(arm):
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.task_file import read_task_file
    from dipa_cli.tasks import load_task
    from lerobot_robot_dipa_point import ROBOTS

    name, options = read_task_file(arm)
    task = load_task(name, **options)
    env = task.make_env()
    operator = load_operator("lerobot-teleop", task, switch="button", stop="stop", absolute=False, scale=0.5,
                             keys={"z.pos": "x.pos"},
                             teleop={"type": "dipa_leader", "follow": "p1", "calibration_dir": CALIBRATION})
    operator.attach(env, iteration=1, sigma=np.zeros(3))
    try:
        state, _ = env.reset(seed=0)
        operator.next_mode(state, 0)
        robot = ROBOTS["p1"]
        x, y = robot.position[:2] + np.clip(robot.target - robot.position[:2], -1, 1)  # where the leader is
        np.testing.assert_allclose(operator.act(state, 0), 0.5 * np.array([x, y, x]), rtol=1e-6)
    finally:
        operator.close()
        env.close()
