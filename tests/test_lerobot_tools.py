"""LeRobot's own editing tools on dipa datasets, and the way back: ``dipa dataset adopt`` after
each ``lerobot-edit-dataset`` operation, and ``import-lerobot`` keeping a mode column.

The operations run in-process through the handlers ``lerobot-edit-dataset`` calls (its
command line only parses the options into the same configs); one slow test runs the command
itself."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from conftest import make_episode, tree_digest
from dipa_cli.cli import cli
from dipa_cli.convert.adopt import adopt
from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate
from dipa_cli.dataset.verify import verify
from dipa_cli.errors import DatasetError

edit = pytest.importorskip("lerobot.scripts.lerobot_edit_dataset")
from lerobot.datasets import LeRobotDataset  # noqa: E402
from lerobot.datasets.dataset_tools import add_features  # noqa: E402

SIGMA_2 = [0.01, 0.02, 0.03, 0.04]


def make_source(root: Path, spec, seed: int) -> Path:
    """A dipa dataset of two iterations (Σ_2 recorded by hand), episodes of varied lengths."""
    rng = np.random.default_rng(seed)
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes([make_episode(rng, length=20 + 3 * i, seed=seed * 10 + i) for i in range(3)])
        ds.set_sigma(2, SIGMA_2, full_covariance=False, provenance={"source": "manual"})
        ds.append_episodes([make_episode(rng, length=25 + i, iteration=2, seed=seed * 10 + 3 + i) for i in range(2)])
        ds.compact()
    assert validate(root) == []
    return root


@pytest.fixture
def source(tmp_path, spec) -> Path:
    return make_source(tmp_path / "src", spec, seed=1)


def run_edit(operation, **paths) -> None:
    handler = {edit.DeleteEpisodesConfig: edit.handle_delete_episodes, edit.SplitConfig: edit.handle_split,
               edit.MergeConfig: edit.handle_merge, edit.RemoveFeatureConfig: edit.handle_remove_feature,
               edit.RecomputeStatsConfig: edit.handle_recompute_stats}[type(operation)]
    handler(edit.EditDatasetConfig(operation=operation, **{k: str(v) for k, v in paths.items()}))


def steps(ds: DipaDataset) -> list[tuple]:
    return [(ep.iteration, ep.state.tobytes(), ep.action.tobytes(), ep.disturbance.tobytes(), ep.mode.tobytes())
            for ep in ds.iter_episodes()]


def entries_without_index(ds: DipaDataset) -> list[dict]:
    return [{k: v for k, v in e.items() if k not in ("episode_index", "origin")} for e in ds.episodes_meta]


def assert_adopted(root: Path, sources: list[Path], kept: list[tuple[int, int]]) -> DipaDataset:
    """``root`` is valid, matches its manifest, and holds the source episodes ``kept``
    (source number, episode index) in order, with their data, entries and origin."""
    assert validate(root) == []
    report = verify(root)
    assert report.problems == [], report.problems
    ds = DipaDataset.open(root)
    originals = [DipaDataset.open(s) for s in sources]
    want_steps = [steps(originals[s])[e] for s, e in kept]
    assert steps(ds) == want_steps
    for entry, (s, e) in zip(ds.episodes_meta, kept):
        assert {k: v for k, v in entry.items() if k not in ("episode_index", "origin")} == \
            entries_without_index(originals[s])[e]
        assert entry["origin"] == {"dataset": str(sources[s].resolve()), "episode_index": e}
    assert ds.sigma_history == originals[0].sigma_history
    assert ds.modes == originals[0].modes and ds.task_config == originals[0].task_config
    return ds


def test_adopt_after_delete_episodes_rebuilds_the_sidecar_from_the_source(tmp_path, source):
    out = tmp_path / "short"
    run_edit(edit.DeleteEpisodesConfig(episode_indices=[1, 3]), repo_id="local/src", root=source,
             new_repo_id="local/short", new_root=out)
    assert not (out / "meta/dipa.json").exists()  # what LeRobot's tool leaves
    with pytest.raises(DatasetError, match="plain LeRobot dataset"):
        DipaDataset.open(out)

    adopt(out, [source])
    assert_adopted(out, [source], [(0, 0), (0, 2), (0, 4)])
    with DipaDataset.open(out, write=True) as ds:  # dipa writes on: the next collection appends
        ds.append_episode(make_episode(np.random.default_rng(5), iteration=2))
    assert validate(out) == [] and verify(out).problems == []
    assert LeRobotDataset("local/short", root=out).num_episodes == 4


def test_adopt_after_split_gives_each_part_its_episodes(tmp_path, source):
    run_edit(edit.SplitConfig(splits={"train": [0, 2, 3], "val": [1, 4]}), repo_id="local/src", root=source,
             new_root=tmp_path / "parts")
    for part, kept in (("train", [0, 2, 3]), ("val", [1, 4])):
        adopt(tmp_path / "parts" / part, [source])
        assert_adopted(tmp_path / "parts" / part, [source], [(0, e) for e in kept])


def test_adopt_after_merge_takes_provenance_from_both_sources(tmp_path, spec, source):
    other = make_source(tmp_path / "other", spec, seed=2)
    merged = tmp_path / "merged"
    run_edit(edit.MergeConfig(repo_ids=["a", "b"], roots=[str(source), str(other)]), new_repo_id="local/merged",
             new_root=merged)
    data = merged / "data/chunk-000/file-000.parquet"
    assert not pa.types.is_fixed_size_list(pq.read_schema(data).field("action").type)  # LeRobot's merge: lists

    adopt(merged, [source, other])
    ds = assert_adopted(merged, [source, other], [(0, e) for e in range(5)] + [(1, e) for e in range(5)])
    assert pa.types.is_fixed_size_list(pq.read_schema(data).field("action").type)
    assert ds.iterations == [1, 2]
    with DipaDataset.open(merged, write=True) as writer:  # the rewritten file takes appends and compaction
        writer.append_episode(make_episode(np.random.default_rng(6)))
        writer.compact_all()
    assert validate(merged) == []
    assert LeRobotDataset("local/merged", root=merged).num_frames == ds.num_frames + 40


def test_adopt_after_remove_feature_keeps_the_dipa_columns(tmp_path, source):
    frames = DipaDataset.open(source).num_frames
    extra = tmp_path / "extra"
    add_features(LeRobotDataset("local/src", root=source),
                 {"reward": (np.linspace(0, 1, frames, dtype=np.float32), {"dtype": "float32", "shape": (1,),
                                                                          "names": None})},
                 output_dir=extra, repo_id="local/extra")
    adopt(extra, [source])  # an extra column is no obstacle
    assert_adopted(extra, [source], [(0, e) for e in range(5)])
    plain = tmp_path / "plain"
    run_edit(edit.RemoveFeatureConfig(feature_names=["reward"]), repo_id="local/extra", root=extra,
             new_repo_id="local/plain", new_root=plain)
    adopt(plain, [source])
    assert_adopted(plain, [source], [(0, e) for e in range(5)])
    assert "reward" not in json.loads((plain / "meta/info.json").read_text())["features"]


def test_adopt_refuses_a_removed_dipa_column_and_changes_nothing(tmp_path, source):
    out = tmp_path / "no-eps"
    run_edit(edit.RemoveFeatureConfig(feature_names=["disturbance"]), repo_id="local/src", root=source,
             new_repo_id="local/no-eps", new_root=out)
    before = tree_digest(out)
    result = CliRunner().invoke(cli, ["dataset", "adopt", "--dataset", str(out), "--from", str(source)])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        f"error: {out} has no disturbance feature (removed by an edit?); adopt cannot restore a dipa column: edit "
        f"the dataset again keeping it, or bring the rest in as a new dataset with `dipa dataset import-lerobot`"]
    assert tree_digest(out) == before


def test_adopt_accepts_recomputed_statistics_after_validation(tmp_path, source):
    out = tmp_path / "restats"
    run_edit(edit.RecomputeStatsConfig(), repo_id="local/src", root=source, new_repo_id="local/restats", new_root=out)
    assert any(p.startswith("altered: meta/stats.json") for p in verify(out).problems)
    stats = (out / "meta/stats.json").read_bytes()
    assert "q01" in json.loads(stats)["action"]  # LeRobot's own statistics, kept as they are

    result = CliRunner().invoke(cli, ["dataset", "adopt", "--dataset", str(out)])
    assert result.exit_code == 0, result.output
    assert "its meta/dipa.json kept; valid, manifest resealed" in result.output
    assert verify(out).problems == []
    assert (out / "meta/stats.json").read_bytes() == stats
    assert DipaDataset.open(out).meta == DipaDataset.open(source).meta


def test_adopt_accepts_tasks_modified_in_place(tmp_path, source):
    edited = tmp_path / "edited"
    shutil.copytree(source, edited)
    edit.handle_modify_tasks(edit.EditDatasetConfig(operation=edit.ModifyTasksConfig(new_task="press it"),
                                                    repo_id="local/edited", root=str(edited)))
    assert verify(edited).problems
    adopt(edited)
    assert verify(edited).problems == [] and validate(edited) == []
    assert DipaDataset.open(edited).task_string() == "press it"


def test_adopt_without_a_valid_sidecar_or_sources_is_refused(tmp_path, source):
    out = tmp_path / "short"
    run_edit(edit.DeleteEpisodesConfig(episode_indices=[0]), repo_id="local/src", root=source,
             new_repo_id="local/short", new_root=out)
    before = tree_digest(out)
    with pytest.raises(DatasetError, match="no meta/dipa.json .*--from SRC"):
        adopt(out)
    shutil.copy(source / "meta/dipa.json", out / "meta/dipa.json")  # the source's sidecar does not fit
    with pytest.raises(DatasetError, match="cannot be adopted: .*name the datasets it was made from with --from"):
        adopt(out)
    (out / "meta/dipa.json").unlink()
    assert tree_digest(out) == before
    assert not (out / "meta/manifest.json").exists()


def test_adopt_refuses_sources_of_different_configurations(tmp_path, spec, source):
    from dataclasses import replace

    other = make_source(tmp_path / "other", replace(spec, task_config={"n_objects": 2}), seed=2)
    merged = tmp_path / "merged"
    run_edit(edit.MergeConfig(repo_ids=["a", "b"], roots=[str(source), str(other)]), new_repo_id="local/merged",
             new_root=merged)
    before = tree_digest(merged)
    with pytest.raises(DatasetError, match="not recorded for the same task configuration: the task configuration"):
        adopt(merged, [source, other])
    assert tree_digest(merged) == before


def test_an_episode_found_in_no_source_is_kept_with_unknown_provenance(tmp_path, source):
    out = tmp_path / "short"
    run_edit(edit.DeleteEpisodesConfig(episode_indices=[4]), repo_id="local/src", root=source,
             new_repo_id="local/short", new_root=out)
    data = out / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    action = table.column("action").combine_chunks()
    values = action.flatten().to_numpy().copy()
    values[-1] += 1.0  # the last episode's last action changed, not by a dipa tool
    edited = pa.FixedSizeListArray.from_arrays(pa.array(values, pa.float32()), 4)
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", edited), data)

    result = CliRunner().invoke(cli, ["dataset", "adopt", "--dataset", str(out), "--from", str(source)])
    assert result.exit_code == 0, result.output
    assert "1 episodes found in no source (3): operator, seed, success and duration unknown" in result.output
    ds = DipaDataset.open(out)
    assert validate(out) == []
    unknown = ds.episodes_meta[3]
    assert unknown["operator"] == {"kind": "imported", "id": "unknown"} and unknown["seed"] is None
    assert "origin" not in unknown and unknown["iteration"] == 2
    assert [e["origin"]["episode_index"] for e in ds.episodes_meta[:3]] == [0, 1, 2]


def test_adopt_refuses_a_folder_that_is_not_a_lerobot_dataset(tmp_path, source):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        adopt(tmp_path / "empty", [source])
    with pytest.raises(DatasetError, match="is the folder being adopted"):
        adopt(source, [source])


@pytest.mark.slow
def test_the_lerobot_edit_dataset_command_then_adopt(tmp_path, source):
    """The console script, as a LeRobot user runs it."""
    tool = Path(sys.executable).with_name("lerobot-edit-dataset")
    if not tool.exists():
        pytest.skip("lerobot-edit-dataset is not installed beside this python")
    short = tmp_path / "short"
    done = subprocess.run([str(tool), "--repo_id", "local/src", "--root", str(source), "--new_repo_id", "local/short",
                           "--new_root", str(short), "--operation.type", "delete_episodes",
                           "--operation.episode_indices", "[2]"],
                          env={**os.environ, "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    result = CliRunner().invoke(cli, ["dataset", "adopt", "--dataset", str(short), "--from", str(source)])
    assert result.exit_code == 0, result.output
    assert result.output == (f"{short}: adopted 4 episodes, meta/dipa.json rebuilt from 1 source; "
                             "valid, manifest resealed\n")
    assert_adopted(short, [source], [(0, 0), (0, 1), (0, 3), (0, 4)])


# import-lerobot with a mode column ---------------------------------------------------------

def lerobot_with_modes(root: Path, spec, episodes, mode_values) -> Path:
    """A plain LeRobot dataset (no dipa sidecar, no iteration) with a mode column."""
    features = {"observation.state": {"dtype": "float32", "shape": (7,), "names": spec.state_names},
                "action": {"dtype": "float32", "shape": (4,), "names": spec.action_names},
                "mode": {"dtype": "int64", "shape": (1,), "names": None}}
    ds = LeRobotDataset.create("local/with-modes", fps=spec.fps, root=root, use_videos=False, features=features)
    for ep in episodes:
        for t in range(len(ep)):
            ds.add_frame({"observation.state": ep.state[t], "action": ep.action[t], "task": "toy",
                          "mode": np.array([mode_values[ep.mode[t]]], np.int64)})
        ds.save_episode()
    ds.finalize()
    return root


def test_import_lerobot_keeps_the_mode_column_through_the_mode_table(tmp_path, spec, episodes):
    values = [7, 3, 5, 9]  # the column's own numbering of the four modes
    src = lerobot_with_modes(tmp_path / "plain", spec, episodes[:2], values)
    table = ["--mode", "7=approach:auto", "--mode", "3=reach:manual", "--mode", "5=lift:auto",
             "--mode", "9=place:manual"]
    result = CliRunner().invoke(cli, ["dataset", "import-lerobot", str(src), "--out", str(tmp_path / "dipa"), *table])
    assert result.exit_code == 0, result.output
    ds = DipaDataset.open(tmp_path / "dipa")
    assert validate(tmp_path / "dipa") == []
    assert ds.modes == spec.modes and ds.cycle == [0, 1, 2, 3]
    for original, back in zip(episodes[:2], ds.episodes()):
        np.testing.assert_array_equal(back.mode, original.mode)
        assert back.iteration == 1 and not back.disturbance.any()
    assert ds.episodes_meta[0]["manual_steps"] == int(np.isin(episodes[0].mode, [1, 3]).sum())
    assert ds.episodes_meta[0]["mode_switches"] == episodes[0].mode_switches == 3


def test_import_lerobot_refuses_mode_values_outside_the_table(tmp_path, spec, episodes):
    src = lerobot_with_modes(tmp_path / "plain", spec, episodes[:1], [0, 1, 2, 3])
    out = tmp_path / "dipa"
    for table, message in (
            (["--mode", "0=approach:auto", "--mode", "1=reach:manual"],
             "the mode column holds [2, 3], which the mode table does not map; it maps [0, 1]"),
            ([], "has a mode column; give its mode table, one --mode VALUE=NAME:manual|auto per value it holds"),
            (["--mode", "0=a:auto", "--mode", "0=b:manual"], "names a mode column value twice"),
            (["--mode", "0=a:auto", "--mode", "1=b:auto", "--mode", "2=c:auto", "--mode", "3=d:auto"],
             "no mode is manual"),
            (["--mode", "0=reach"], "'0=reach' is not VALUE=NAME:manual or VALUE=NAME:auto"),
            (["--mode", "0=a:manual", "--mode-name", "x"], "--mode-name names the one mode of data without")):
        result = CliRunner().invoke(cli, ["dataset", "import-lerobot", str(src), "--out", str(out), *table])
        assert result.exit_code == 2, result.output
        assert message in result.output and result.output.count("\n") == 1, result.output
        assert not out.exists()


def test_import_lerobot_without_a_mode_column_still_labels_one_manual_mode(tmp_path, spec, episodes):
    from test_lerobot_interop import write_with_lerobot

    src = tmp_path / "plain"
    write_with_lerobot(src, spec, episodes[:1], with_dipa_fields=False)
    result = CliRunner().invoke(cli, ["dataset", "import-lerobot", str(src), "--out", str(tmp_path / "a"),
                                      "--mode", "0=reach:manual"])
    assert result.exit_code == 2 and "has no mode feature; a mode table (--mode) maps" in result.output
    result = CliRunner().invoke(cli, ["dataset", "import-lerobot", str(src), "--out", str(tmp_path / "b")])
    assert result.exit_code == 0, result.output
    ds = DipaDataset.open(tmp_path / "b")
    assert ds.modes == [{"id": 0, "name": "manual", "manual": True}] and not ds.episodes()[0].mode.any()
