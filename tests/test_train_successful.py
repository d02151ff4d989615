"""``dipa train --successful-only``: failed demonstrations are not trained on, and the
checkpoint says so; without it every episode is used, as before."""

from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.learning.checkpoints import load_set, policies_dir
from dipa_cli.rollout.collect import CollectConfig, collect
from test_human import initial_state, presses_to_button

TINY = ("--seeds", 1, "--epochs", 2, "--hidden", "8", "--val-fraction", 0)


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def human_dataset(root):
    """Three human episodes of reach: 0 and 2 reach the button, 1 is ended early (a failure)."""
    first, _ = presses_to_button(initial_state(1, 0), episode=0)
    last, _ = presses_to_button(initial_state(1, 2), episode=2)
    events = first + [{"episode": 1, "step": 2, "key": "ESCAPE"}] + last
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=3, operator="human",
                          operator_options={"events": events}))
    assert [e["success"] for e in DipaDataset.open(root).episodes_meta] == [True, False, True]


def training_meta(root):
    system, = load_set(root, 1).systems
    return system.meta["training"]


def test_successful_only_leaves_out_failed_episodes_and_records_it(tmp_path):
    root = tmp_path / "ds"
    human_dataset(root)
    code, _, err = run("train", "--dataset", root, "--iter", 1, *TINY, "--successful-only")
    assert code == 0, err
    meta = training_meta(root)
    assert sorted(meta["train_episodes"] + meta["val_episodes"]) == [0, 2]
    assert meta["episode_selection"] == {"successful_only": True, "left_out_episodes": [1]}

    code, _, err = run("train", "--dataset", root, "--iter", 1, *TINY)
    assert code == 0, err
    meta = training_meta(root)
    assert sorted(meta["train_episodes"] + meta["val_episodes"]) == [0, 1, 2]
    assert "episode_selection" not in meta


def test_successful_only_with_no_success_is_one_line(tmp_path):
    root = tmp_path / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=2, operator="human",
                          operator_options={"events": [{"step": 0, "key": "ESCAPE"}, {"episode": 1, "step": 0,
                                                                                  "key": "ESCAPE"}]}))
    code, _, err = run("train", "--dataset", root, "--iter", 1, *TINY, "--successful-only")
    assert code == 2 and "no successful episodes" in err and err.count("\n") == 1
    assert not policies_dir(root, 1).exists()
