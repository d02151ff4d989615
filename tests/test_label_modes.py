"""``dipa dataset label-modes`` on datasets written by LeRobot's own writer."""

import numpy as np
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate

LeRobotDataset = pytest.importorskip("lerobot.datasets.lerobot_dataset").LeRobotDataset

STATE = ["x", "y", "z", "gripper"]
ACTION = ["dx", "dy", "dz", "dgripper"]
FPS = 10

RULES = """\
min_run = 2
cycle = ["move", "grasp", "carry"]

[policy]
action_inputs = ["x", "y", "z"]

[[modes]]
name = "move"
manual = true

[[modes]]
name = "grasp"
manual = false
delta = { "dgripper" = -0.1 }
[[modes.when]]
rate = "gripper"
max = -0.5

[[modes]]
name = "carry"
manual = true
[[modes.when]]
name = "gripper"
max = 0.5
[[modes.when]]
speed = ["x", "y", "z"]
min = 0.1
"""


def pick(rng, closed_from_start=False):
    """An arm that moves to an object with its gripper open, closes it over five frames (one
    flickering frame of noise in the middle of the move), then carries; (states, actions, true
    modes)."""
    move, grasp, carry = 8, 5, 7
    gripper = np.r_[np.ones(move), np.linspace(0.9, 0.1, grasp), np.full(carry, 0.1)]
    if closed_from_start:
        gripper[:] = 0.1
    xyz = np.cumsum(np.where(np.arange(move + grasp + carry)[:, None] < move + grasp, [0.3, 0.1, 0.0],
                             [0.0, 0.2, 0.3]), axis=0)
    xyz[move:move + grasp] = xyz[move - 1]  # still while grasping
    state = np.column_stack([xyz + rng.normal(0, 0.001, xyz.shape), gripper]).astype(np.float32)
    state[4, 3] = 0.9  # a blip: frame 3 reads as "closing" for one frame, which min_run joins to the move
    action = np.vstack([np.diff(state, axis=0), np.zeros((1, 4))]).astype(np.float32)
    return state, action, np.r_[np.zeros(move), np.ones(grasp), np.full(carry, 2)].astype(np.int64)


@pytest.fixture(scope="module")
def lerobot_dataset(tmp_path_factory):
    """Written once for the module: label-modes never modifies its source."""
    rng = np.random.default_rng(0)
    episodes = [pick(rng), pick(rng), pick(rng, closed_from_start=True), pick(rng)]
    root = tmp_path_factory.mktemp("lerobot") / "recorded"
    write_lerobot(root, episodes)
    return root, episodes


def write_lerobot(root, episodes, mode_values=None):
    """``episodes`` (state, action, mode) written by LeRobot's own writer; with ``mode_values``
    (mode → column value), a ``mode`` column too."""
    features = {"observation.state": {"dtype": "float32", "shape": (4,), "names": STATE},
                "action": {"dtype": "float32", "shape": (4,), "names": ACTION}}
    if mode_values is not None:
        features["mode"] = {"dtype": "int64", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("local/arm", fps=FPS, root=root, use_videos=False, features=features)
    for state, action, modes in episodes:
        for t in range(len(state)):
            frame = {"observation.state": state[t], "action": action[t], "task": "pick"}
            if mode_values is not None:
                frame["mode"] = np.array([mode_values[modes[t]]], np.int64)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


def test_modes_are_labelled_checked_against_the_cycle_and_trained_on(lerobot_dataset, tmp_path):
    source, episodes = lerobot_dataset
    rules = tmp_path / "rules.toml"
    rules.write_text(RULES)
    out = tmp_path / "labelled"
    result = CliRunner().invoke(cli, ["dataset", "label-modes", str(source), "--rules", str(rules),
                                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "left out: episode 2, frame 0: begins in carry" in result.stderr
    assert validate(out) == []
    ds = DipaDataset.open(out)
    assert ds.task_name == "declared" and [m["name"] for m in ds.modes] == ["move", "grasp", "carry"]
    labelled = list(ds.iter_episodes())
    assert len(labelled) == 3
    for ep, (_, _, truth) in zip(labelled, [episodes[0], episodes[1], episodes[3]]):
        # the rate reads ahead to the next frame: the grasp is labelled one frame early
        np.testing.assert_array_equal(ep.mode, np.r_[truth[1:], truth[-1]])
        assert ep.mode[3] == 0  # the blip joined the move
        assert list(np.unique(ep.mode)) == [0, 1, 2]
    runner = CliRunner()
    trained = runner.invoke(cli, ["train", "--dataset", str(out), "--iter", "1", "--method", "bcpa", "--seeds", "1",
                                  "--epochs", "5", "--patience", "5"])
    assert trained.exit_code == 0, trained.output
    assert (out / "dipa/policies/iter-001/current.json").exists()


@pytest.mark.parametrize("rules, message", [
    (RULES.replace('rate = "gripper"', 'rate = "wrist"'), "rate must name state dimensions"),
    (RULES.replace("[[modes.when]]\nrate", "[[modes.when]]\nrates"), "a condition is a table of"),
    (RULES.replace('[[modes.when]]\nrate = "gripper"\nmax = -0.5\n', ""), "exactly one mode must have no conditions"),
    (RULES.replace('cycle = ["move", "grasp", "carry"]', 'cycle = ["move", "lift"]'), "cycle must name"),
    ("fps = 3\n" + RULES, "may not declare fps"),
    (RULES.replace("max = -0.5", "max = nan"), "must be a finite number"),
    (RULES.replace("max = -0.5", "max = -inf"), "must be a finite number"),
    (RULES.replace("max = 0.5", "max = inf"), "must be a finite number"),
    (RULES.replace('rate = "gripper"', 'rate = "__import__(\'os\').system(\'touch pwned\')"'),
     "rate must name state dimensions"),
    (RULES.replace('name = "gripper"', 'name = "{0.__class__.__mro__}"'), "{0.__class__.__mro__}"),
    (RULES.replace('name = "grasp"', 'name = "${HOME}$(id)"'), "cycle must name"),
    (RULES.replace('cycle = ["move", "grasp", "carry"]', "cycle = [\"move\"]")
     + "".join(f'[[modes]]\nname = "extra{i}"\nmanual = true\n[[modes.when]]\nname = "x"\nmin = {i}\n'
               for i in range(300)), "1 to 256 tables, got a list of 303"),
    ("modes = [", "is not valid TOML"),
])
def test_bad_rules_are_one_line_and_write_nothing(lerobot_dataset, tmp_path, rules, message):
    assert_refused(lerobot_dataset[0], tmp_path, rules, message)


def assert_refused(source, tmp_path, rules, message):
    """label-modes with ``rules`` ends in one line holding ``message`` and writes nothing."""
    path = tmp_path / "rules.toml"
    path.write_text(rules)
    result = CliRunner().invoke(cli, ["dataset", "label-modes", str(source), "--rules", str(path),
                                      "--out", str(tmp_path / "labelled")])
    assert result.exit_code == 2 and message in result.output, result.output
    assert result.output.count("\n") == 1 and not (tmp_path / "labelled").exists()


COLUMN_RULES = """\
cycle = ["move", "grasp", "carry"]

[[modes]]
name = "move"
manual = true
column = 10

[[modes]]
name = "grasp"
manual = false
column = 20
delta = { "dgripper" = -0.1 }

[[modes]]
name = "carry"
manual = true
column = 30
"""


@pytest.fixture(scope="module")
def lerobot_dataset_with_modes(tmp_path_factory):
    """A LeRobot dataset whose ``mode`` column holds 10, 20, 30 for move, grasp, carry; the third
    episode begins in the carry."""
    rng = np.random.default_rng(1)
    episodes = [pick(rng), pick(rng), pick(rng)]
    episodes[2] = (*episodes[2][:2], np.full_like(episodes[2][2], 2))
    root = tmp_path_factory.mktemp("lerobot") / "with-modes"
    write_lerobot(root, episodes, mode_values=[10, 20, 30])
    return root, episodes


def test_a_mode_column_labels_the_modes_of_a_trainable_task(lerobot_dataset_with_modes, tmp_path):
    source, episodes = lerobot_dataset_with_modes
    rules = tmp_path / "rules.toml"
    rules.write_text(COLUMN_RULES)
    out = tmp_path / "labelled"
    result = CliRunner().invoke(cli, ["dataset", "label-modes", str(source), "--rules", str(rules), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "left out: episode 2, frame 0: begins in carry" in result.stderr
    assert validate(out) == []
    ds = DipaDataset.open(out)
    assert ds.task_name == "declared" and ds.task_config["source"]["column"] == [10, 20, 30]
    for ep, (_, _, truth) in zip(ds.iter_episodes(), episodes[:2]):
        np.testing.assert_array_equal(ep.mode, truth)
    trained = CliRunner().invoke(cli, ["train", "--dataset", str(out), "--iter", "1", "--method", "bcpa",
                                       "--seeds", "1", "--epochs", "5", "--patience", "5"])
    assert trained.exit_code == 0, trained.output


@pytest.mark.parametrize("rules, message", [
    (COLUMN_RULES.replace("column = 30\n", ""), "with column, every mode gives one"),
    (COLUMN_RULES.replace("column = 30", "column = 20"), "must be a different whole number"),
    (COLUMN_RULES.replace("column = 30", "column = 40"),
     "holds [30], which the mode table does not map; it maps [10, 20, 40]"),
    (COLUMN_RULES + '[[modes.when]]\nname = "gripper"\nmax = 0.5\n', "with column, every mode gives one"),
])
def test_bad_column_rules_are_one_line_and_write_nothing(lerobot_dataset_with_modes, tmp_path, rules, message):
    assert_refused(lerobot_dataset_with_modes[0], tmp_path, rules, message)


@pytest.mark.parametrize("special", ["fifo", "/dev/zero"])
def test_rules_that_are_not_a_regular_file_are_refused_unread(lerobot_dataset, tmp_path, special):
    if special == "fifo":
        import os

        special = tmp_path / "rules.toml"
        os.mkfifo(special)
    result = CliRunner().invoke(cli, ["dataset", "label-modes", str(lerobot_dataset[0]), "--rules", str(special),
                                      "--out", str(tmp_path / "labelled")])
    assert result.exit_code == 2 and "not a regular file" in result.output, result.output
    assert result.output.count("\n") == 1 and not (tmp_path / "labelled").exists()
