"""collect, train and compact on a read-only dataset and on a full disk: one ``error:`` line,
exit status 2, the dataset as it was (every committed file), and it still validates.

Read-only: ``chmod -R a-w``, or, as root (whom modes do not stop), a read-only bind mount. A full
disk: a small tmpfs filled to a few KiB (root with the right to mount), and, anywhere, a file
size limit (``RLIMIT_FSIZE``: writes past it fail with EFBIG) in the command's process.
"""

from __future__ import annotations

import contextlib
import os
import resource
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from conftest import tree_digest
from dipa_cli.cli import cli

REACH = ("--task", "reach", "--iter", "1", "--commit-every", "0")
COMMANDS = {
    "collect": lambda root: ("collect", *REACH, "--episodes", "2", "--seed", "7", "--dataset", root),
    "train": lambda root: ("train", "--dataset", root, "--iter", "1", "--seeds", "1", "--epochs", "1",
                           "--device", "cpu"),
    "compact": lambda root: ("dataset", "compact", "--dataset", root),
}


def invoke(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A reach dataset of two collections (two data files, for compact to merge)."""
    root = tmp_path_factory.mktemp("full") / "ds"
    for seed in ("0", "1"):
        code, _, err = invoke("collect", *REACH, "--episodes", "2", "--seed", seed, "--dataset", root)
        assert code == 0, err
    return root


def run(args, limit: int | None = None) -> tuple[int, str]:
    """The command, in this process, or with ``limit`` in a child limited to files of that size."""
    if limit is None:
        code, _, err = invoke(*args)
        return code, err

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    proc = subprocess.run([sys.executable, "-m", "dipa_cli", *map(str, args)], capture_output=True, text=True,
                          preexec_fn=limited, timeout=300)
    return proc.returncode, proc.stderr


def assert_refused_and_kept(code: int, err: str, root: Path, before: dict, says: str) -> None:
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert says in err, err
    after = {rel: h for rel, h in tree_digest(root).items() if not rel.startswith("dipa/")}
    assert after == {rel: h for rel, h in before.items() if not rel.startswith("dipa/")}
    code, out, err = invoke("dataset", "validate", "--dataset", root)
    assert code == 0, (out, err)


def mount(*args) -> bool:
    return subprocess.run(["mount", *args], capture_output=True).returncode == 0


@contextlib.contextmanager
def read_only(folder: Path):
    if os.geteuid() != 0:
        modes = {p: p.stat().st_mode for p in [folder, *folder.rglob("*")]}
        for p in modes:
            p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
        try:
            yield
        finally:
            for p, mode in modes.items():
                p.chmod(mode)
        return
    if not (mount("--bind", str(folder), str(folder)) and mount("-o", "remount,bind,ro", str(folder))):
        subprocess.run(["umount", str(folder)], capture_output=True)
        pytest.skip("as root, modes do not stop writes, and a read-only bind mount is not permitted here")
    try:
        yield
    finally:
        unmount(folder)


@pytest.mark.parametrize("command", COMMANDS)
def test_a_read_only_dataset_is_refused_in_one_line(template, tmp_path, command):
    root = tmp_path / "ds"
    shutil.copytree(template, root)
    before = tree_digest(root)
    with read_only(root):
        code, err = run(COMMANDS[command](root))
    assert_refused_and_kept(code, err, root, before, "is read-only here")


def test_evaluate_on_a_read_only_dataset_is_refused_before_its_episodes(template, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(template, root)
    code, _, err = invoke(*COMMANDS["train"](root))
    assert code == 0, err
    before = tree_digest(root)
    with read_only(root):
        code, out, err = invoke("evaluate", "--dataset", root, "--iter", "1", "--test-episodes", "2", "--workers", "1")
    assert code == 2 and err.count("\n") == 1 and "is read-only here" in err, err
    assert "episode" not in out  # refused before any test episode ran
    assert tree_digest(root) == before


@contextlib.contextmanager
def small_disk(folder: Path, template: Path, free: int):
    """``template`` copied onto a tmpfs at ``folder`` with ``free`` bytes left on it."""
    if os.geteuid() != 0 or not mount("-t", "tmpfs", "-o", "size=4m", "tmpfs", str(folder)):
        pytest.skip("mounting a small tmpfs is not permitted here (the file size limit case runs instead)")
    try:
        shutil.copytree(template, folder / "ds")
        avail = os.statvfs(folder).f_bavail * os.statvfs(folder).f_frsize
        with open(folder / "filler", "wb") as f:
            f.truncate(0)
            os.posix_fallocate(f.fileno(), 0, max(avail - free, 1))
        yield folder / "ds"
    finally:
        unmount(folder)


def unmount(folder: Path) -> None:
    """Unmount ``folder``; lazily when a file in it is still open (so that a failing test leaves no mount)."""
    if subprocess.run(["umount", str(folder)], capture_output=True).returncode != 0:
        subprocess.run(["umount", "-l", str(folder)], check=True)


@pytest.mark.parametrize("command", COMMANDS)
def test_a_full_disk_is_one_line_and_keeps_what_was_committed(template, tmp_path, command):
    disk = tmp_path / "disk"
    disk.mkdir()
    with small_disk(disk, template, free=24 * 1024) as root:  # room for some of the command's files
        before = tree_digest(root)
        code, err = run(COMMANDS[command](root))
        assert_refused_and_kept(code, err, root, before, "the disk is full")
        (disk / "filler").unlink()
        code, err = run(COMMANDS[command](root))  # with room again, it works
        assert code == 0, err


@pytest.mark.parametrize("command", COMMANDS)
def test_a_file_size_limit_is_one_line_and_keeps_what_was_committed(template, tmp_path, command):
    root = tmp_path / "ds"
    shutil.copytree(template, root)
    before = tree_digest(root)
    code, err = run(COMMANDS[command](root), limit=4096)
    assert_refused_and_kept(code, err, root, before, "the size this process or file system allows")
    code, err = run(COMMANDS[command](root))
    assert code == 0, err
