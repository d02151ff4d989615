"""Format 2: the robot's state in observation.state, the scene's in observation.environment_state;
``dipa dataset upgrade`` for format 1 datasets."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from conftest import tree_digest
from dipa_cli.cli import cli
from dipa_cli.convert import upgrade as upgrade_module
from dipa_cli.convert.import_lerobot import ModeLabel, import_lerobot
from dipa_cli.dataset import DatasetSpec, DipaDataset, Episode
from dipa_cli.dataset.validate import validate
from dipa_cli.dataset.verify import verify
from dipa_cli.errors import DatasetError, DipaError
from dipa_cli.tasks.registry import load_task

FORMAT_1 = Path(__file__).parent / "data" / "format-1-before-pace"
"""``datasets/sample`` as committed before the pick-and-place ``pace`` option existed: format 1,
no ``pace`` in its configuration (recorded at the fast pace, the only one there was)."""
SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "sample"


def run(*args):
    result = CliRunner().invoke(cli, list(map(str, args)))
    return result.exit_code, result.stdout, result.stderr


def old_columns(root: Path) -> dict[str, np.ndarray]:
    """The format 1 data files' columns as written, read with pyarrow alone."""
    tables = [pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet"))]
    return {name: np.concatenate([np.asarray(t.column(name).to_pylist(), np.float32) for t in tables])
            for name in ("observation.state", "action", "disturbance", "mode")}


@pytest.fixture
def format_1(tmp_path) -> Path:
    root = tmp_path / "old"
    shutil.copytree(FORMAT_1, root)
    return root


@pytest.mark.parametrize("name", ["pick_place", "reach", "soil_flatten", "soil_fill"])
def test_every_task_declares_robot_and_environment_state(name):
    task = load_task(name)
    environment = set(task.environment_state_names)
    assert task.robot_state_names and task.environment_state_names
    assert environment <= set(task.state_names)
    assert [n for n in task.state_names if n in environment] == list(task.environment_state_names)
    assert set(task.robot_state_names) | environment == set(task.state_names)


def test_a_written_dataset_has_both_states_named_and_reads_back_the_full_state(tmp_path):
    task = load_task("pick_place", n_objects=2)
    rng = np.random.default_rng(3)
    states = rng.normal(size=(12, len(task.state_names))).astype(np.float32)
    mode = np.repeat([0, 1, 2, 3], 3)
    episode = Episode(state=states, action=rng.normal(size=(12, 4)), disturbance=np.zeros((12, 4)), mode=mode,
                      iteration=1)
    root = tmp_path / "ds"
    with DipaDataset.create(root, DatasetSpec.from_task(task, method="dipa")) as ds:
        ds.append_episode(episode)
    features = json.loads((root / "meta/info.json").read_text())["features"]
    assert features["observation.state"]["names"] == ["gripper.x", "gripper.y", "gripper.z", "gripper.theta"]
    assert features["observation.environment_state"]["names"] == list(task.environment_state_names)
    table = pq.read_table(root / "data/chunk-000/file-000.parquet")
    np.testing.assert_array_equal(np.asarray(table.column("observation.state").to_pylist()), states[:, :4])
    np.testing.assert_array_equal(np.asarray(table.column("observation.environment_state").to_pylist()),
                                  states[:, 4:])
    (read,) = DipaDataset.open(root).episodes()
    np.testing.assert_array_equal(read.state, states)
    assert validate(root) == []


def test_a_format_1_dataset_is_refused_with_the_upgrade_command(format_1):
    before = tree_digest(format_1)
    with pytest.raises(DatasetError, match=r"dipa format 1 dataset.*dipa dataset upgrade --dataset"):
        DipaDataset.open(format_1)
    for command in (["dataset", "info", "--dataset", format_1], ["dataset", "validate", "--dataset", format_1],
                    ["train", "--dataset", format_1, "--iter", 1]):
        code, _, err = run(*command)
        assert code == 2 and err.count("\n") == 1 and f"dipa dataset upgrade --dataset {format_1}" in err
    assert tree_digest(format_1) == before


def test_upgrade_splits_the_state_fills_the_pace_and_changes_no_number(format_1):
    old = old_columns(format_1)
    old_meta = json.loads((format_1 / "meta/dipa.json").read_text())
    old_stats = json.loads((format_1 / "meta/stats.json").read_text())
    assert "pace" not in old_meta["task"]["config"]

    code, out, err = run("dataset", "upgrade", "--dataset", format_1)
    assert code == 0, err
    assert "format 1 -> 2" in out and "pace = fast" in out
    assert validate(format_1) == [] and verify(format_1).problems == []

    ds = DipaDataset.open(format_1)
    assert ds.task_config == {**old_meta["task"]["config"], "pace": "fast"}
    assert ds.environment_state_names == ["object0.x", "object0.y", "object0.z", "n_moved"]
    episodes = ds.episodes()
    # what training, Σ and export read: the same arrays as before, to the bit
    np.testing.assert_array_equal(np.concatenate([e.state for e in episodes]), old["observation.state"])
    np.testing.assert_array_equal(np.concatenate([e.action for e in episodes]), old["action"])
    np.testing.assert_array_equal(np.concatenate([e.disturbance for e in episodes]), old["disturbance"])
    np.testing.assert_array_equal(np.concatenate([e.mode for e in episodes]), old["mode"].reshape(-1))
    assert {k: v for k, v in ds.meta.items() if k not in ("format_version", "task", "environment_state_names")} \
        == {k: v for k, v in old_meta.items() if k not in ("format_version", "task")}

    new_stats = json.loads((format_1 / "meta/stats.json").read_text())
    for stat, values in old_stats["observation.state"].items():
        if stat == "count":
            assert new_stats["observation.environment_state"][stat] == values
        else:
            assert new_stats["observation.state"][stat] + new_stats["observation.environment_state"][stat] == values
    episode_stats = pq.read_table(format_1 / "meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
    assert len(episode_stats["stats/observation.state/mean"]) == 4
    assert len(episode_stats["stats/observation.environment_state/mean"]) == 4

    # the checkpoint trained before the upgrade still fits and still acts on the same states
    from dipa_cli.learning.checkpoints import load_set

    task = load_task("pick_place", **ds.task_config)
    (system,) = load_set(format_1, 1, task).systems
    assert system.manual_action(episodes[0].state[3], 1).shape == (4,)

    code, out, _ = run("dataset", "upgrade", "--dataset", format_1)
    assert code == 0 and "nothing to do" in out


def test_an_interrupted_upgrade_leaves_the_format_1_dataset_as_it_was(format_1, monkeypatch):
    before = tree_digest(format_1)

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(upgrade_module, "write_episodes_file", fail)
    with pytest.raises(OSError, match="disk full"):
        upgrade_module.upgrade(format_1)
    assert tree_digest(format_1) == before


def test_an_altered_copy_is_not_upgraded(format_1):
    path = format_1 / "data/chunk-000/file-000.parquet"
    data = bytearray(path.read_bytes())
    data[100] ^= 1
    path.write_bytes(bytes(data))
    before = tree_digest(format_1)
    code, _, err = run("dataset", "upgrade", "--dataset", format_1)
    assert code == 2 and "does not match its manifest" in err and err.count("\n") == 1
    assert tree_digest(format_1) == before


def test_a_dataset_of_a_newer_format_is_refused(tmp_path):
    root = tmp_path / "newer"
    shutil.copytree(SAMPLE, root)
    meta = json.loads((root / "meta/dipa.json").read_text())
    (root / "meta/dipa.json").write_text(json.dumps({**meta, "format_version": 3}))
    for command in ("info", "upgrade"):
        code, _, err = run("dataset", command, "--dataset", root)
        assert code == 2 and "written by a newer dipa" in err


def test_the_sample_is_format_2():
    ds = DipaDataset.open(SAMPLE)
    assert ds.meta["format_version"] == 2 and ds.environment_state_names
    assert validate(SAMPLE) == [] and verify(SAMPLE).problems == []


def test_import_lerobot_joins_the_robot_and_environment_state(tmp_path):
    out = tmp_path / "imported"
    sample = DipaDataset.open(SAMPLE)
    imported = import_lerobot(SAMPLE, out,
                              mode_table=[ModeLabel(m["id"], m["name"], m["manual"]) for m in sample.modes]).dataset
    assert imported.state_names == sample.state_names  # the robot's names first, as in the sample
    assert imported.environment_state_names == sample.environment_state_names
    np.testing.assert_array_equal(np.concatenate([e.state for e in imported.episodes()]),
                                  np.concatenate([e.state for e in sample.episodes()]))
    np.testing.assert_array_equal(np.concatenate([e.mode for e in imported.episodes()]),
                                  np.concatenate([e.mode for e in sample.episodes()]))


def test_lerobot_reads_the_two_states_of_an_upgraded_dataset(format_1):
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    old = old_columns(format_1)["observation.state"]
    upgrade_module.upgrade(format_1)
    lr = lerobot_dataset.LeRobotDataset("local/upgraded", root=format_1)
    for frame in (0, len(old) - 1):
        item = lr[frame]
        np.testing.assert_array_equal(item["observation.state"].numpy(), old[frame, :4])
        np.testing.assert_array_equal(item["observation.environment_state"].numpy(), old[frame, 4:])
    assert lr.meta.features["observation.environment_state"]["names"][-1] == "n_moved"
    assert lr.meta.stats["observation.environment_state"]["mean"].shape == (4,)


def edit_sidecar(root: Path, change) -> None:
    path = root / "meta/dipa.json"
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("change, problem", [
    (lambda m: m.update(environment_state_names=["n_moved", "object0.x", "object0.y", "object0.z"]),
     "in the state's order"),
    (lambda m: m.update(environment_state_names=["object0.x", "elsewhere.x"]), "must be state names"),
    (lambda m: m.update(environment_state_names=list(m["state_names"])), "needs at least one"),
])
def test_environment_state_names_that_do_not_fit_the_state_are_problems(tmp_path, change, problem):
    root = tmp_path / "sample"
    shutil.copytree(SAMPLE, root)
    edit_sidecar(root, change)
    code, _, err = run("dataset", "validate", "--dataset", root)
    assert code == 2 and problem in err


def test_a_missing_environment_state_feature_is_refused_on_open(tmp_path):
    root = tmp_path / "sample"
    shutil.copytree(SAMPLE, root)
    info = json.loads((root / "meta/info.json").read_text())
    del info["features"]["observation.environment_state"]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="observation.environment_state has shape None"):
        DipaDataset.open(root)


def test_a_recording_exported_before_the_split_gets_the_tasks_environment_state():
    from dipa_cli.convert.mcap_import import recording_spec

    task = load_task("reach")
    spec = DatasetSpec.from_task(task, method="dipa")
    metadata = {"dipa.task": {"name": spec.task_name, "config": json.dumps(spec.task_config),
                              "method": json.dumps(spec.method), "modes": json.dumps(spec.modes),
                              "cycle": json.dumps(spec.cycle), "state_names": json.dumps(spec.state_names),
                              "action_names": json.dumps(spec.action_names), "fps": str(spec.fps)}}
    assert recording_spec(metadata, Path("old.mcap")).environment_state_names == ["button.x", "button.y"]
    metadata["dipa.task"]["environment_state_names"] = json.dumps(["button.y"])
    with pytest.raises(DipaError, match="environment state names differ"):
        recording_spec(metadata, Path("new.mcap"))


def test_upgrade_of_an_experiment_folder_upgrades_every_dataset_in_it(tmp_path):
    experiment = tmp_path / "study"
    for name in ("run-a", "run-b"):
        shutil.copytree(FORMAT_1, experiment / name)
    (experiment / "experiment.json").write_text("{}")
    runner = CliRunner()
    result = runner.invoke(cli, ["dataset", "upgrade", "--experiment", str(experiment)])
    assert result.exit_code == 0, result.output
    assert [line.split(":")[0] for line in result.output.splitlines()] == [str(experiment / "run-a"),
                                                                         str(experiment / "run-b")]
    assert all("format 1 -> 2" in line for line in result.output.splitlines())
    assert all(validate(experiment / name) == [] for name in ("run-a", "run-b"))
    again = runner.invoke(cli, ["dataset", "upgrade", "--experiment", str(experiment)])
    assert again.exit_code == 0 and again.output.count("nothing to do") == 2
    for args in ([], ["--dataset", str(experiment / "run-a"), "--experiment", str(experiment)]):
        refused = runner.invoke(cli, ["dataset", "upgrade", *args])
        assert refused.exit_code == 2 and "one of --dataset and --experiment" in refused.output


def test_upgrade_of_an_experiment_folder_refuses_a_linked_dataset_and_changes_nothing(tmp_path):
    experiment, elsewhere = tmp_path / "study", tmp_path / "elsewhere"
    shutil.copytree(FORMAT_1, experiment / "run-a")
    shutil.copytree(FORMAT_1, elsewhere)
    (experiment / "run-b").symlink_to(elsewhere, target_is_directory=True)
    before = tree_digest(experiment), tree_digest(elsewhere)
    result = CliRunner().invoke(cli, ["dataset", "upgrade", "--experiment", str(experiment)])
    assert result.exit_code == 2 and "symbolic link" in result.output and "Traceback" not in result.output
    assert (tree_digest(experiment), tree_digest(elsewhere)) == before


def test_a_no_pa_dataset_recorded_before_the_operator_style_is_continued_as_it_was_driven(tmp_path):
    """Before ``operator_style`` existed the no-PA scripted operator walked the PA segments: a
    dataset whose configuration lacks the option reads as ``pa_segments``, and collection asks
    for that style instead of switching to the present default mid-dataset."""
    task = load_task("pick_place", partial_automation=False, pace="fast", operator_style="pa_segments")
    spec = DatasetSpec.from_task(task, method="bc")
    older = {k: v for k, v in spec.task_config.items() if k != "operator_style"}
    root = tmp_path / "older"
    DipaDataset.create(root, DatasetSpec(**{**spec.__dict__, "task_config": older})).close()
    assert json.loads((root / "meta/dipa.json").read_text())["task"]["config"] == older
    assert DipaDataset.open(root).task_config == {**older, "operator_style": "pa_segments"}

    collect = ["collect", "--task", "pick_place", "--method", "bc", "--option", "pace=fast", "--iter", 1,
               "--episodes", 1, "--dataset", root]
    code, _, err = run(*collect)
    assert code == 2 and err.count("\n") == 1
    assert '"pa_segments" there, "manual" asked' in err and "--option operator_style=pa_segments" in err
    code, _, err = run(*collect, "--option", "operator_style=pa_segments")
    assert code == 0, err
    assert validate(root) == [] and DipaDataset.open(root).num_episodes == 1
