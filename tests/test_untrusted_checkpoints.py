"""Checkpoints from another machine are untrusted input, and one training's seeds are one
atomic checkpoint set: hostile checkpoints are refused in one line (exit 2) without writing
anything, inside or outside the dataset, and a killed training never leaves a mix."""

import fcntl
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from safetensors.numpy import load as load_safetensors
from safetensors.numpy import save as save_safetensors

from conftest import tree_digest
from dipa_cli.cli import cli
from dipa_cli.errors import DipaError
from dipa_cli.learning.checkpoints import _locked, load_set
from dipa_cli.learning.system import sha256_hex
from dipa_cli.loop.steps import TrainIterationConfig, train_iteration
from dipa_cli.rollout.collect import CollectConfig, collect

TINY = ["--epochs", "3", "--patience", "3"]
SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "sample"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("untrusted") / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=4))
    train_iteration(TrainIterationConfig(dataset=root, iteration=1, seeds=1, train={"epochs": 3, "patience": 3}))
    return root


@pytest.fixture
def dataset_copy(trained, tmp_path):
    """A fresh copy of the trained dataset and, beside it, a folder a hostile checkpoint aims at
    (holding copies of the real checkpoint's files, so following a path there would work)."""
    ds = tmp_path / "ds"
    shutil.copytree(trained, ds)
    outside = tmp_path / "outside"
    shutil.copytree(seed_dir(ds), outside / "seed-0")
    return ds, outside


def pointer_path(ds: Path, k: int = 1) -> Path:
    return ds / f"dipa/policies/iter-{k:03d}/current.json"


def current(ds: Path, k: int = 1) -> dict:
    return json.loads(pointer_path(ds, k).read_text())


def seed_dir(ds: Path, seed: int = 0) -> Path:
    return pointer_path(ds).parent / current(ds)["set"] / f"seed-{seed}"


def vouch(ds: Path, seed: int = 0) -> None:
    """Make current.json vouch for the (tampered) system.json, as an attacker would."""
    pointer = current(ds)
    data = (seed_dir(ds, seed) / "system.json").read_bytes()
    for entry in pointer["seeds"]:
        if entry["seed"] == seed:
            entry["sha256"] = sha256_hex(data)
    pointer_path(ds).write_text(json.dumps(pointer))


def edit_system(ds: Path, change) -> None:
    path = seed_dir(ds) / "system.json"
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))
    vouch(ds)


def write_network(ds: Path, data: bytes, name: str = "action") -> None:
    """Replace a network file and make system.json and current.json vouch for it."""
    (seed_dir(ds) / f"{name}.safetensors").write_bytes(data)
    edit_system(ds, lambda m: m["networks"][name].update(sha256=sha256_hex(data)))


def tensors(ds: Path, name: str = "action") -> dict:
    return load_safetensors((seed_dir(ds) / f"{name}.safetensors").read_bytes())


def refused(args, watched, match: str):
    """The command exits 2 with exactly one line on stderr, ``error: ...match...``, no
    traceback, and every watched folder keeps its bytes."""
    before = [tree_digest(w) for w in watched]
    result = CliRunner().invoke(cli, [str(a) for a in args])
    lines = result.stderr.splitlines()
    assert result.exit_code == 2, (result.output, result.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert match in lines[0], lines[0]
    assert "Traceback" not in result.output + result.stderr
    assert [tree_digest(w) for w in watched] == before
    return lines[0]


def read_commands(ds: Path):
    return [["evaluate", "--dataset", ds, "--iter", 1, "--test-episodes", 1, "--workers", 1],
            ["update-disturbance", "--dataset", ds, "--iter", 1]]


# Hostile checkpoints, each refused by every command that reads checkpoints ------------------

def _file_up_and_out(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"].update(file="../../../../../outside/seed-0/action.safetensors"))


def _file_absolute(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"].update(file=str(outside / "seed-0/action.safetensors")))


def _network_file_is_a_link(ds, outside):
    (seed_dir(ds) / "action.safetensors").unlink()
    (seed_dir(ds) / "action.safetensors").symlink_to(outside / "seed-0/action.safetensors")


def _system_json_is_a_link(ds, outside):
    (seed_dir(ds) / "system.json").unlink()
    (seed_dir(ds) / "system.json").symlink_to(outside / "seed-0/system.json")


def _system_json_is_a_fifo(ds, outside):
    (seed_dir(ds) / "system.json").unlink()
    os.mkfifo(seed_dir(ds) / "system.json")


def _bad_json(ds, outside):
    (seed_dir(ds) / "system.json").write_text('{"format": "dipa.learned-system", ')
    vouch(ds)


def _wrong_type(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"].update(hidden="64,64"))


def _missing_key(ds, outside):
    edit_system(ds, lambda m: m.pop("training"))


def _nan_in_json(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"]["input_norm"]["mean"].__setitem__(0, float("nan")))


def _norm_of_wrong_length(ds, outside):
    edit_system(ds, lambda m: m["networks"]["mode"]["input_norm"]["std"].pop())


def _input_not_a_state(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"]["inputs"].__setitem__(0, "nowhere"))


def _absurd_hidden_sizes(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"].update(hidden=[65536] * 16))


def _absurd_header_length(ds, outside):
    data = (seed_dir(ds) / "action.safetensors").read_bytes()
    write_network(ds, (1 << 62).to_bytes(8, "little") + data[8:])


def _bad_header(ds, outside):
    data = (seed_dir(ds) / "action.safetensors").read_bytes()
    n = int.from_bytes(data[:8], "little")
    write_network(ds, data[:8] + b"{" + b"x" * (n - 1) + data[8 + n:])


def _hidden_65536_by_64(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"].update(hidden=[65536] * 64))


def _deeply_nested_system_json(ds, outside):
    (seed_dir(ds) / "system.json").write_text("[" * 100_000 + "]" * 100_000)
    vouch(ds)


def _file_dot_dot(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"].update(file=".."))


def _file_with_a_newline(ds, outside):
    edit_system(ds, lambda m: m["networks"]["action"].update(file="action\n.safetensors"))


def _truncated(ds, outside):
    write_network(ds, (seed_dir(ds) / "action.safetensors").read_bytes()[:-8])


def _transposed_weight(ds, outside):
    t = tensors(ds)
    t["linears.0.weight"] = np.ascontiguousarray(t["linears.0.weight"].T)
    write_network(ds, save_safetensors(t))


def _wrong_dtype(ds, outside):
    t = tensors(ds)
    t["linears.1.bias"] = t["linears.1.bias"].view(np.int32)
    write_network(ds, save_safetensors(t))


def _renamed_tensor(ds, outside):
    t = tensors(ds)
    t["linears.9.bias"] = t.pop("linears.1.bias")
    write_network(ds, save_safetensors(t))


def _nan_weight(ds, outside):
    t = tensors(ds, "mode")
    t["linears.2.weight"][0, 0] = np.nan
    write_network(ds, save_safetensors(t), "mode")


def _state_names_of_another_task(ds, outside):
    edit_system(ds, lambda m: m.update(state_names=m["state_names"][::-1]))


def _action_names_of_another_task(ds, outside):
    def rename(meta):
        meta["action_names"] = [f"other.{n}" for n in meta["action_names"]]
        meta["networks"]["action"]["outputs"] = meta["action_names"]
    edit_system(ds, rename)


def _unvouched_system_json(ds, outside):
    path = seed_dir(ds) / "system.json"
    path.write_text(path.read_text().replace('"seed": 0', '"seed": 0 '))


def _pointer_up_and_out(ds, outside):
    pointer = current(ds)
    pointer["set"] = "../../../../outside"
    pointer_path(ds).write_text(json.dumps(pointer))


def _pointer_bad_json(ds, outside):
    pointer_path(ds).write_text("{")


def _pointer_names_a_missing_set(ds, outside):
    pointer = current(ds)
    pointer["set"] = "set-0123456789abcdef"
    pointer_path(ds).write_text(json.dumps(pointer))


def _set_folder_is_a_link(ds, outside):
    target = seed_dir(ds).parent
    shutil.copytree(target, outside / "set")
    shutil.rmtree(target)
    target.symlink_to(outside / "set")


def _seed_folder_is_a_link(ds, outside):
    shutil.rmtree(seed_dir(ds))
    seed_dir(ds).symlink_to(outside / "seed-0")


def _iteration_folder_is_a_link(ds, outside):
    folder = pointer_path(ds).parent
    shutil.copytree(folder, outside / "iter-001")
    shutil.rmtree(folder)
    folder.symlink_to(outside / "iter-001")


def _policies_folder_is_a_link(ds, outside):
    shutil.move(ds / "dipa/policies", outside / "policies")
    (ds / "dipa/policies").symlink_to(outside / "policies")


HOSTILE = {
    _file_up_and_out: "is not a plain name",
    _file_absolute: "is not a plain name",
    _network_file_is_a_link: "is a symbolic link",
    _system_json_is_a_link: "is a symbolic link",
    _system_json_is_a_fifo: "is not a regular file",
    _bad_json: "is not valid JSON",
    _wrong_type: "does not match dipa-learned-system.schema.json: networks/action/hidden",
    _missing_key: "'training' is a required property",
    _nan_in_json: "NaN is not a JSON number",
    _norm_of_wrong_length: "network 'mode': input_norm has 5 means and 4 stds",
    _input_not_a_state: "inputs ['nowhere'] are not state names",
    _absurd_hidden_sizes: "more than the 1073741824 dipa reads",
    _absurd_header_length: "is not the safetensors file of the network",
    _hidden_65536_by_64: "does not match dipa-learned-system.schema.json: networks/action/hidden",
    _deeply_nested_system_json: "system.json",
    _file_dot_dot: "is not a plain name",
    _file_with_a_newline: "is not a plain name",
    _bad_header: "is not a readable safetensors file",
    _truncated: "is not the safetensors file of the network",
    _transposed_weight: "linears.0.weight is float32",
    _wrong_dtype: "linears.1.bias is int32",
    _renamed_tensor: "holds tensors",
    _nan_weight: "holds NaN or infinite weights",
    _state_names_of_another_task: "state names",
    _action_names_of_another_task: "action names",
    _unvouched_system_json: "sha256 does not match",
    _pointer_up_and_out: "does not match dipa-checkpoint-set.schema.json: set",
    _pointer_bad_json: "is not valid JSON",
    _pointer_names_a_missing_set: "which is not there",
    _set_folder_is_a_link: "is a symbolic link",
    _seed_folder_is_a_link: "is a symbolic link",
    _iteration_folder_is_a_link: "is a symbolic link",
    _policies_folder_is_a_link: "is a symbolic link",
}


@pytest.mark.parametrize("command", ["evaluate", "update-disturbance"])
@pytest.mark.parametrize("tamper", list(HOSTILE), ids=lambda f: f.__name__.strip("_"))
def test_a_hostile_checkpoint_is_refused_in_one_line_and_nothing_is_written(dataset_copy, tamper, command):
    ds, outside = dataset_copy
    tamper(ds, outside)
    args = {c[0]: c for c in read_commands(ds)}[command]
    refused(args, [ds, outside], HOSTILE[tamper])
    assert not (ds / "dipa/evaluations").exists()


@pytest.mark.parametrize("tamper", [_iteration_folder_is_a_link, _policies_folder_is_a_link],
                         ids=lambda f: f.__name__.strip("_"))
def test_train_does_not_write_through_a_link(dataset_copy, tamper):
    ds, outside = dataset_copy
    tamper(ds, outside)
    refused(["train", "--dataset", ds, "--iter", 1, "--seeds", 1, *TINY], [ds, outside], "is a symbolic link")


def test_train_does_not_write_through_a_linked_dipa_folder(dataset_copy):
    ds, outside = dataset_copy
    shutil.move(ds / "dipa", outside / "dipa")
    (ds / "dipa").symlink_to(outside / "dipa")
    refused(["train", "--dataset", ds, "--iter", 1, "--seeds", 1, *TINY], [ds, outside], "is a symbolic link")
    refused(read_commands(ds)[0], [ds, outside], "is a symbolic link")


def legacy_sample(tmp_path: Path) -> Path:
    """A copy of the sample with its checkpoint set moved back to the layout datasets written
    before sets have: ``iter-001/seed-0/`` and no ``current.json``."""
    ds = tmp_path / "sample"
    shutil.copytree(SAMPLE, ds)
    iteration = ds / "dipa/policies/iter-001"
    (set_dir,) = iteration.glob("set-*")
    (set_dir / "seed-0").rename(iteration / "seed-0")
    set_dir.rmdir()
    (iteration / "current.json").unlink()
    return ds


def test_the_layout_before_sets_with_a_linked_seed_folder_is_refused(tmp_path):
    ds, outside = legacy_sample(tmp_path), tmp_path / "outside"
    shutil.move(ds / "dipa/policies/iter-001/seed-0", outside)
    (ds / "dipa/policies/iter-001/seed-0").symlink_to(outside)
    for args in read_commands(ds):
        refused(args, [ds, outside], "is a symbolic link")


@pytest.mark.parametrize("name", ["../../x", "a/b", ".hidden", "/tmp/x"])
def test_an_evaluation_name_must_be_a_plain_name(dataset_copy, name):
    ds, outside = dataset_copy
    refused([*read_commands(ds)[0], "--name", name], [ds, outside, ds.parent], "is not a plain name")


def test_an_evaluation_folder_that_is_a_link_is_refused(dataset_copy):
    ds, outside = dataset_copy
    (outside / "evaluations").mkdir()
    (ds / "dipa/evaluations").symlink_to(outside / "evaluations")
    refused(read_commands(ds)[0], [ds, outside], "is a symbolic link")


# train checks everything before it changes anything ----------------------------------------

def test_train_refuses_a_network_larger_than_a_checkpoint_may_hold(dataset_copy):
    """The library call, without the option's bound: the network's own input and output widths count."""
    ds, outside = dataset_copy
    before = [tree_digest(ds), tree_digest(outside)]
    with pytest.raises(DipaError, match="more than the 1073741824 a checkpoint may hold"):
        train_iteration(TrainIterationConfig(dataset=ds, iteration=1, seeds=1, force=True,
                                             train={"epochs": 1, "hidden": (65536, 4097)}))
    assert [tree_digest(ds), tree_digest(outside)] == before


@pytest.mark.parametrize("options, match", [
    (["--lr", "0"], "Invalid value for '--lr'"),
    (["--first-seed", "-1"], "Invalid value for '--first-seed'"),
    (["--val-fraction", "1"], "Invalid value for '--val-fraction'"),
    (["--device", "cuda"], "no CUDA device"),
    (["--hidden", "65536,65536"], "a checkpoint may hold"),
    (["--hidden", ",".join(["4"] * 17)], "up to 16 widths"),
])
def test_train_with_bad_options_keeps_the_old_set(dataset_copy, options, match):
    ds, outside = dataset_copy
    if "cuda" in options:
        import torch

        if torch.cuda.is_available():
            pytest.skip("this machine has a CUDA device")
    refused(["train", "--dataset", ds, "--iter", 1, "--seeds", 1, *TINY, *options], [ds, outside], match)


def test_train_refuses_episodes_with_nan(dataset_copy):
    ds, outside = dataset_copy
    data = ds / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    state = table.column("observation.state").to_pylist()
    state[3][1] = float("nan")
    column = pa.array(state, type=table.schema.field("observation.state").type)
    pq.write_table(table.set_column(table.schema.get_field_index("observation.state"), "observation.state", column),
                   data)
    line = refused(["train", "--dataset", ds, "--iter", 1, "--seeds", 1, *TINY], [ds, outside],
                   "observation.state has NaN or infinite values")
    assert "nothing is trained" in line


# One set per training ----------------------------------------------------------------------

@pytest.fixture
def failing_second_seed(monkeypatch):
    """Training fails on seed 1 where a diverging training would: once its first network is
    trained (seeds train as one stack, so seed 0's first network is trained too)."""
    import dipa_cli.learning.train as train_module
    from dipa_cli.errors import DipaError

    real = train_module._network_result

    def fail_on_seed_1(spec, net, data, curves, config):
        if config.seed == 1:
            raise DipaError("stop")
        return real(spec, net, data, curves, config)

    monkeypatch.setattr(train_module, "_network_result", fail_on_seed_1)


def train_failing_on_seed_1(ds):
    from dipa_cli.errors import DipaError

    with pytest.raises(DipaError, match="stop"):
        train_iteration(TrainIterationConfig(dataset=ds, iteration=1, seeds=2, train={"epochs": 3}))


def verified(ds) -> bool:
    result = CliRunner().invoke(cli, ["dataset", "verify", "--dataset", str(ds)])
    return result.exit_code == 0 and "files match the manifest" in result.stdout


def test_a_failed_training_leaves_the_old_set_and_sweeps_leftovers(dataset_copy, failing_second_seed):
    ds, _ = dataset_copy
    policies = tree_digest(ds / "dipa/policies")
    leftover = ds / "dipa/.staging-iter-001-set.tmp-0badc0de/seed-0"
    leftover.mkdir(parents=True)
    (leftover / "system.json").write_text("{}")
    train_failing_on_seed_1(ds)
    assert tree_digest(ds / "dipa/policies") == policies
    assert sorted(p.name for p in (ds / "dipa").iterdir()) == ["policies"]
    assert verified(ds)


def test_temporaries_of_trainings_before_one_convention_are_ignored_then_swept(dataset_copy, failing_second_seed):
    """Trainings once wrote their files through ``.<name>.<random>.tmp``; one killed then may have
    left such a file in a dataset: no unlisted file to verify, and the next training removes it."""
    ds, _ = dataset_copy
    leftover = pointer_path(ds).parent / ".current.json.k1ll3d.tmp"
    leftover.write_text("{")
    assert verified(ds)
    train_failing_on_seed_1(ds)
    assert not leftover.exists() and verified(ds)


def test_a_set_being_read_is_kept_until_the_next_training(dataset_copy, failing_second_seed):
    ds, _ = dataset_copy
    folder = pointer_path(ds).parent
    old = current(ds)["set"]
    with _locked(folder, fcntl.LOCK_SH):  # a reader in the middle of load_set
        train_iteration(TrainIterationConfig(dataset=ds, iteration=1, seeds=1, first_seed=2, train={"epochs": 3}))
        assert (folder / old / "seed-0/system.json").exists()
    new = current(ds)
    assert new["set"] != old and [s["seed"] for s in new["seeds"]] == [2]
    loaded = load_set(ds, 1)
    assert loaded.name == new["set"] and loaded.seeds == [2]
    assert verified(ds)
    # the next training sweeps the old set, and records that in the manifest before it trains
    train_failing_on_seed_1(ds)
    assert sorted(p.name for p in folder.iterdir()) == ["current.json", new["set"]]
    assert current(ds) == new and verified(ds)


def test_the_layout_before_sets_is_read_then_replaced(tmp_path):
    ds = legacy_sample(tmp_path)
    legacy = ds / "dipa/policies/iter-001/seed-0"
    result = CliRunner().invoke(cli, ["evaluate", "--dataset", str(ds), "--iter", "1", "--test-episodes", "1",
                                      "--workers", "1"])
    assert result.exit_code == 0, result.stderr
    metrics = json.loads((ds / "dipa/evaluations/iter-001/metrics.json").read_text())
    assert metrics["policy_set"] is None
    assert metrics["policies"] == [{"path": "dipa/policies/iter-001/seed-0", "seed": 0,
                                    "sha256": sha256_hex((legacy / "system.json").read_bytes())}]
    result = CliRunner().invoke(cli, ["train", "--dataset", str(ds), "--iter", "1", "--seeds", "1", "--force", *TINY])
    assert result.exit_code == 0, result.stderr
    assert not legacy.exists() and (seed_dir(ds) / "system.json").exists()
    result = CliRunner().invoke(cli, ["dataset", "verify", "--dataset", str(ds)])
    assert result.exit_code == 0 and "files match the manifest" in result.stdout


# A killed training ---------------------------------------------------------------------------

def kill_training_after_its_first_seed(ds: Path) -> None:
    """``train --seeds 3`` in a subprocess, SIGKILLed once its first seed is written."""
    args = [sys.executable, "-m", "dipa_cli", "train", "--dataset", str(ds), "--iter", "1", "--seeds", "3", "--force",
            "--epochs", "3000", "--patience", "3000"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    first_seed = str(ds / "dipa" / ".staging-iter-001-set.tmp-*" / "seed-0" / "system.json")
    deadline = time.time() + 120
    while not glob.glob(first_seed) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:  # it ended by itself: the assertion below says how
        pass
    _, err = proc.communicate(timeout=120)
    assert glob.glob(first_seed), f"the training ended before its first seed was seen: {err.decode()[-500:]}"
    assert not glob.glob(str(ds / "dipa" / ".staging-iter-001-set.tmp-*" / "seed-2" / "system.json"))


def test_after_a_killed_training_readers_see_the_old_complete_set(tmp_path):
    ds = tmp_path / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=ds, episodes=4))
    train_iteration(TrainIterationConfig(dataset=ds, iteration=1, seeds=2, train={"epochs": 3, "patience": 3}))
    old = current(ds)
    kill_training_after_its_first_seed(ds)
    assert current(ds) == old

    run = CliRunner()
    result = run.invoke(cli, ["update-disturbance", "--dataset", str(ds), "--iter", "1"])
    assert result.exit_code == 0, result.stderr
    provenance = json.loads((ds / "meta/dipa.json").read_text())["sigma_history"][-1]["provenance"]
    expected = [{"path": f"dipa/policies/iter-001/{old['set']}/seed-{s['seed']}", "sha256": s["sha256"],
                 "seed": s["seed"]} for s in old["seeds"]]
    assert provenance["policy_set"] == old["set"] and provenance["policies"] == expected
    result = run.invoke(cli, ["evaluate", "--dataset", str(ds), "--iter", "1", "--test-episodes", "1",
                              "--workers", "1"])
    assert result.exit_code == 0, result.stderr
    metrics = json.loads((ds / "dipa/evaluations/iter-001/metrics.json").read_text())
    assert metrics["policy_set"] == old["set"] and metrics["policies"] == expected
    assert metrics["training_seeds"] == [0, 1]
    result = run.invoke(cli, ["dataset", "verify", "--dataset", str(ds)])
    assert result.exit_code == 0, result.stdout  # the staging folder is outside what the manifest covers

    result = run.invoke(cli, ["train", "--dataset", str(ds), "--iter", "1", "--seeds", "1", "--force", *TINY])
    assert result.exit_code == 0, result.stderr
    assert not list((ds / "dipa").glob(".staging-*"))
    assert sorted(p.name for p in pointer_path(ds).parent.iterdir()) == ["current.json", current(ds)["set"]]
    assert run.invoke(cli, ["dataset", "verify", "--dataset", str(ds)]).exit_code == 0


def test_after_a_killed_first_training_there_are_no_policies(tmp_path):
    ds = tmp_path / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=ds, episodes=4))
    kill_training_after_its_first_seed(ds)
    for args in read_commands(ds):
        refused(args, [ds], "no trained policies for iteration 1")
    result = CliRunner().invoke(cli, ["train", "--dataset", str(ds), "--iter", "1", "--seeds", "1", *TINY])
    assert result.exit_code == 0, result.stderr
    assert not list((ds / "dipa").glob(".staging-*"))
