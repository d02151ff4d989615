"""Bad input to ``dipa dataset ...``: one line on stderr, exit status 2, nothing changed on disk."""

import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import make_episode, tree_digest
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset


@pytest.fixture
def dataset_dir(tmp_path, spec):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        rng = np.random.default_rng(0)
        ds.append_episodes([make_episode(rng, seed=i) for i in range(3)])
    return root


def run(*args):
    result = CliRunner().invoke(cli, list(map(str, args)))
    return result.exit_code, result.stdout, result.stderr


def test_info_and_validate_on_a_good_dataset(dataset_dir):
    code, out, _ = run("dataset", "info", "--dataset", dataset_dir)
    assert code == 0
    assert "3 episodes, 120 frames at 10 fps" in out
    assert "scripted:test-op×3" in out
    code, out, _ = run("dataset", "validate", "--dataset", dataset_dir)
    assert code == 0 and "valid" in out


def break_v21(root):
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps(info | {"codebase_version": "v2.1"}))


def break_truncate(root):
    path = root / "data/chunk-000/file-000.parquet"
    path.write_bytes(path.read_bytes()[:200])


def break_sidecar_mode(root):
    meta = json.loads((root / "meta/dipa.json").read_text())
    meta["modes"][0]["manual"] = "yes"
    (root / "meta/dipa.json").write_text(json.dumps(meta))


def break_remove_sidecar(root):
    (root / "meta/dipa.json").unlink()


@pytest.mark.parametrize("breakage, message", [
    (break_v21, "LeRobot v2.1 dataset; dipa reads v3.0"),
    (break_truncate, "cannot be read"),
    (break_sidecar_mode, "does not match its schema"),
    (break_remove_sidecar, "plain LeRobot dataset (no meta/dipa.json)"),
])
@pytest.mark.parametrize("command", ["validate", "info"])
def test_broken_dataset_gives_one_line_and_exit_2(dataset_dir, breakage, message, command):
    breakage(dataset_dir)
    before = tree_digest(dataset_dir)
    code, out, err = run("dataset", command, "--dataset", dataset_dir)
    if command == "info" and breakage is break_truncate:  # info reads no frames
        assert code == 0
        return
    assert code == 2
    assert err.count("\n") == 1 and message in err and "Traceback" not in err
    assert tree_digest(dataset_dir) == before


@pytest.mark.parametrize("make, message", [
    (lambda p: None, "does not exist"),
    (lambda p: p.mkdir(), "is not a dataset"),
    (lambda p: p.write_text("x"), "is not a folder"),
])
def test_not_a_dataset(tmp_path, make, message):
    target = tmp_path / "thing"
    make(target)
    code, _, err = run("dataset", "validate", "--dataset", target)
    assert code == 2 and message in err and err.count("\n") == 1


def test_help_imports_no_heavy_library():
    code = ("import sys, click; from dipa_cli.cli import cli\n"
            "def paths(group, prefix):\n"
            "    for name, cmd in group.commands.items():\n"
            "        yield prefix + [name]\n"
            "        if isinstance(cmd, click.Group):\n"
            "            yield from paths(cmd, prefix + [name])\n"
            "for args in [[]] + list(paths(cli, [])):\n"
            "    try:\n        cli(args + ['--help'], standalone_mode=False)\n    except SystemExit: pass\n"
            "heavy = [m for m in ('torch', 'lerobot', 'mujoco', 'pandas', 'matplotlib') if m in sys.modules]\n"
            "print('HEAVY=' + ','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.count("Usage:") >= 14  # the group, every command and every dataset subcommand
    assert out.strip().splitlines()[-1] == "HEAVY="


def test_a_closed_stdout_ends_the_command_quietly():
    """`dipa … | head -1`: once the reader has gone, no error line and no traceback."""
    import os
    import subprocess
    import sys

    read, write = os.pipe()
    os.close(read)  # the reader is gone before the command writes a byte
    proc = subprocess.run([sys.executable, "-m", "dipa_cli", "methods"], stdout=write,
                          stderr=subprocess.PIPE, text=True, timeout=60)
    os.close(write)
    assert proc.returncode == 141 and proc.stderr == ""
