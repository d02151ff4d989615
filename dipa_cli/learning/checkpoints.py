"""Checkpoint sets: the trained systems of one iteration of a dataset, one atomic unit per
training, read as untrusted input (a dataset may come from another machine).

    <dataset>/dipa/policies/iter-003/
      current.json           the iteration's set: its name and each seed's system.json sha256
      set-<id>/seed-<s>/     one training's checkpoint folders (layout in ``system.py``)
      crossfit/              fold systems of the last held-out Σ estimate

Writing (``new_set``, under the dataset's writer lock): a training writes every seed into a
staging folder ``dipa/.staging-iter-003-set.tmp-<hex>/`` (outside ``dipa/policies/``, which the
content manifest covers), renames it to ``set-<id>`` once every seed is written, then replaces
``current.json`` in one commit with the manifest's entries of the new set (``storage.Transaction``).
A reader finds the old set or the new one: never a mix, never none; ``verify`` checks only the
set ``current.json`` names (another is one replaced, or one a killed training left).

Reading (``load_set``) holds a shared ``flock`` on the iteration folder while it resolves
``current.json`` and loads every seed; the systems then live in memory. A replaced set is
removed only under an exclusive lock taken without waiting, so never while it is being loaded;
what cannot be removed at once, and every staging folder a killed process left, is swept by
the next training (``sweep``), under the writer lock.

Datasets written before sets existed hold ``iter-<k>/seed-<s>/`` and no ``current.json``; those
folders are read as the iteration's set (its name is null) until a training replaces them.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Iterator

from dipa_cli.artifacts import POLICIES_DIR
from dipa_cli.dataset import layout, manifest, paths
from dipa_cli.dataset.paths import check_name, check_no_links
from dipa_cli.dataset.storage import Transaction, dumps_json
from dipa_cli.errors import DipaError
from dipa_cli.learning.system import MAX_JSON_BYTES, SYSTEM_FILE, LearnedSystem, parse_json, sha256_hex

CURRENT_FILE = "current.json"
CROSSFIT_DIR = "crossfit"
SET_FORMAT = "dipa.checkpoint-set"
SET_FORMAT_VERSION = 1
SET_SCHEMA = "dipa-checkpoint-set.schema.json"
STAGING_PREFIX = ".staging-"
_SET_NAME = re.compile(r"set-[0-9a-f]{16}")
_SEED_NAME = re.compile(r"seed-(\d+)")
_ITERATION_NAME = re.compile(r"iter-(\d{3,})")


def policies_dir(dataset: Path, iteration: int) -> Path:
    return Path(dataset) / POLICIES_DIR / f"iter-{iteration:03d}"


def seed_dir_name(seed: int) -> str:
    return f"seed-{seed}"


@dataclass(frozen=True)
class CheckpointSet:
    """The complete set of one iteration, loaded."""

    iteration: int
    name: str | None
    """``set-<id>``; None for seed folders written before sets existed."""
    systems: tuple[LearnedSystem, ...]

    @property
    def seeds(self) -> list[int]:
        return [s.seed for s in self.systems]

    def provenance(self, root: Path) -> dict[str, Any]:
        """Which set was used, with each seed's folder and system.json sha256, for the record of
        whatever was computed from it (a Σ, an evaluation)."""
        return {"policy_set": self.name,
                "policies": [{"path": s.directory.relative_to(root).as_posix(), "sha256": s.system_sha256,
                              "seed": s.seed} for s in self.systems]}


def _no_policies(root: Path, iteration: int) -> DipaError:
    return DipaError(f"no trained policies for iteration {iteration} in {root}; "
                     f"run `dipa train --dataset {root} --iter {iteration}` first")


def _read_pointer(folder: Path, iteration: int) -> dict[str, Any] | None:
    """``current.json`` of an iteration folder, checked; None when there is none."""
    path = folder / CURRENT_FILE
    if not os.path.lexists(path):
        return None
    pointer = parse_json(paths.read_file(path, MAX_JSON_BYTES), path, SET_SCHEMA)
    check_name(pointer["set"], f"{path}: set")
    seeds = [s["seed"] for s in pointer["seeds"]]
    if pointer["iteration"] != iteration:
        raise DipaError(f"{path} is the set of iteration {pointer['iteration']}, not {iteration}")
    if len(set(seeds)) != len(seeds):
        raise DipaError(f"{path} lists seeds {seeds} with repeats")
    return pointer


def _legacy_seeds(root: Path, folder: Path) -> list[int]:
    """Seeds of the complete seed folders directly in ``folder`` (the layout before sets)."""
    seeds = []
    for entry in os.scandir(folder):
        match = _SEED_NAME.fullmatch(entry.name)
        if match:
            check_no_links(root, Path(entry.path).relative_to(root), "checkpoint")
            if os.path.lexists(Path(entry.path) / SYSTEM_FILE):
                seeds.append(int(match.group(1)))
    return sorted(seeds)


def set_seeds(root: Path, iteration: int) -> list[int]:
    """The seeds of iteration k's set, from ``current.json`` (or the seed folders of the layout
    before sets) without loading them; [] when there is none."""
    root = Path(root)
    folder = policies_dir(root, iteration)
    check_no_links(root, folder.relative_to(root), "checkpoints")
    if not folder.is_dir():
        return []
    pointer = _read_pointer(folder, iteration)
    return _legacy_seeds(root, folder) if pointer is None else sorted(s["seed"] for s in pointer["seeds"])


def load_set(root: Path, iteration: int, task=None) -> CheckpointSet:
    """Iteration k's complete set, every file checked (``LearnedSystem.load``), each seed's
    system.json against the sha256 ``current.json`` records, and, given ``task``, that every
    system fits it."""
    root = Path(root)
    folder = policies_dir(root, iteration)
    check_no_links(root, folder.relative_to(root), "checkpoints")
    if not folder.is_dir():
        raise _no_policies(root, iteration)
    with _locked(folder, fcntl.LOCK_SH):
        pointer = _read_pointer(folder, iteration)
        if pointer is None:
            name, set_dir = None, folder
            expected = {seed: None for seed in _legacy_seeds(root, folder)}
        else:
            name, set_dir = pointer["set"], folder / pointer["set"]
            check_no_links(root, set_dir.relative_to(root), "checkpoint set")
            if not set_dir.is_dir():
                raise DipaError(f"{folder / CURRENT_FILE} names {name}, which is not there")
            expected = {s["seed"]: s["sha256"] for s in pointer["seeds"]}
        if not expected:
            raise _no_policies(root, iteration)
        systems = []
        for seed, sha256 in sorted(expected.items()):
            directory = set_dir / seed_dir_name(seed)
            check_no_links(root, directory.relative_to(root), "checkpoint")
            system = LearnedSystem.load(directory)
            if sha256 is not None and system.system_sha256 != sha256:
                raise DipaError(f"{directory / SYSTEM_FILE}: sha256 does not match {folder / CURRENT_FILE}")
            if system.seed != seed:
                raise DipaError(f"{directory / SYSTEM_FILE} records training seed {system.seed}, "
                                f"not {seed}")
            systems.append(system)
    methods = sorted({s.method for s in systems})
    if len(methods) > 1:
        raise DipaError(f"the checkpoints of iteration {iteration} in {root} were trained for "
                        f"different methods ({', '.join(methods)})")
    for system in systems if task is not None else ():
        system.check_fits(task)
    return CheckpointSet(iteration=iteration, name=name, systems=tuple(systems))


# Writing (under the dataset's writer lock) --------------------------------------------------

def check_writable(root: Path, iteration: int) -> None:
    """Refuse when ``dipa/``, ``dipa/policies`` or the iteration folder is a link: writing
    through it would write outside the dataset."""
    root = Path(root)
    check_no_links(root, policies_dir(root, iteration).relative_to(root), "checkpoints")


def _staging(root: Path, iteration: int, what: str) -> Path:
    return (Path(root) / layout.ARTIFACTS_DIR
            / f"{STAGING_PREFIX}iter-{iteration:03d}-{what}{layout.TMP_MARK}{uuid.uuid4().hex[:8]}")


class SetBuilder:
    """Seed folders of one training, staged until ``new_set`` publishes them together."""

    def __init__(self, root: Path, iteration: int):
        self.root, self.iteration = Path(root), iteration
        self.staging = _staging(root, iteration, "set")
        self._seeds: list[int] = []
        self.published: Path | None = None
        """The set folder, once published."""

    def seed_dir(self, seed: int) -> Path:
        """The staged checkpoint folder of ``seed`` to train into."""
        self._seeds.append(seed)
        return self.staging / seed_dir_name(seed)

    def _publish(self) -> None:
        if not self._seeds:
            raise DipaError("a checkpoint set needs at least one seed")
        seeds = []
        for seed in sorted(set(self._seeds)):
            system_json = self.staging / seed_dir_name(seed) / SYSTEM_FILE
            seeds.append({"seed": seed, "sha256": sha256_hex(system_json.read_bytes())})
        folder = policies_dir(self.root, self.iteration)
        name = f"set-{uuid.uuid4().hex[:16]}"
        folder.mkdir(parents=True, exist_ok=True)
        os.rename(self.staging, folder / name)
        pointer = {"format": SET_FORMAT, "version": SET_FORMAT_VERSION, "iteration": self.iteration,
                   "set": name, "seeds": seeds}
        # the switch, in one commit with the manifest's entries of the new set: a process killed
        # at any point leaves a dataset that verifies (a set that is not current is not checked)
        with Transaction(self.root) as tx:
            tx.record(folder.relative_to(self.root))
            tx.stage_bytes((folder / CURRENT_FILE).relative_to(self.root), dumps_json(pointer))
            tx.commit()
        self.published = folder / name
        _sweep_iteration(folder, keep=name)


@contextlib.contextmanager
def new_set(root: Path, iteration: int) -> Iterator[SetBuilder]:
    """Train into ``builder.seed_dir(seed)`` inside the block; when it ends without an error
    the seeds become iteration k's set in one switch, else they are discarded and the old set
    stays."""
    check_writable(root, iteration)
    builder = SetBuilder(root, iteration)
    builder.staging.mkdir(parents=True)
    try:
        yield builder
        builder._publish()
    finally:
        shutil.rmtree(builder.staging, ignore_errors=True)


@contextlib.contextmanager
def new_crossfit(root: Path, iteration: int, before_replacing: Callable[[Path], None]) -> Iterator[Path]:
    """A staging folder for fold systems, put in place of ``iter-<k>/crossfit`` when the block
    ends without an error (only the Σ update, under the writer lock, reads it);
    ``before_replacing(folder)`` is called first when there is a folder to replace (to drop its
    manifest entries)."""
    check_writable(root, iteration)
    staging = _staging(root, iteration, CROSSFIT_DIR)
    replaced = _staging(root, iteration, f"{CROSSFIT_DIR}-replaced")
    staging.mkdir(parents=True)
    try:
        yield staging
        final = policies_dir(root, iteration) / CROSSFIT_DIR
        final.parent.mkdir(parents=True, exist_ok=True)
        if os.path.lexists(final):
            before_replacing(final)
            os.rename(final, replaced)
        os.rename(staging, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        shutil.rmtree(replaced, ignore_errors=True)


def sweep(root: Path) -> list[Path]:
    """Remove what killed trainings left (staging folders, temporary files) and replaced sets
    that no reader holds; returns the iteration folders changed (for the manifest). Only under
    the writer lock: every staging folder then belongs to a process that is gone."""
    root = Path(root)
    artifacts = root / layout.ARTIFACTS_DIR
    if os.path.isdir(artifacts) and not os.path.islink(artifacts):
        for entry in os.scandir(artifacts):
            if entry.name.startswith(STAGING_PREFIX):
                _remove(Path(entry.path))
    policies = root / POLICIES_DIR
    if not os.path.isdir(policies) or os.path.islink(policies):
        return []
    changed = []
    for entry in sorted(os.scandir(policies), key=lambda e: e.name):
        match = _ITERATION_NAME.fullmatch(entry.name)
        if not match or not entry.is_dir(follow_symlinks=False):
            continue
        folder = Path(entry.path)
        try:
            pointer = _read_pointer(folder, int(match.group(1)))
        except DipaError:  # a damaged current.json: nothing in the folder is certainly stale
            continue
        if pointer is not None and _sweep_iteration(folder, keep=pointer["set"]):
            changed.append(folder)
    return changed


def _sweep_iteration(folder: Path, keep: str) -> bool:
    """Remove every set but ``keep``, the seed folders of the layout before sets and temporary
    files, if no reader holds the folder; whether anything was removed."""
    with _locked(folder, fcntl.LOCK_EX | fcntl.LOCK_NB) as held:
        if not held:
            return False
        stale = [Path(e.path) for e in os.scandir(folder)
                 if (_SET_NAME.fullmatch(e.name) and e.name != keep) or _SEED_NAME.fullmatch(e.name)
                 or manifest.is_temporary(PurePosixPath(e.name))]
        for path in stale:
            _remove(path)
        return bool(stale)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def _locked(folder: Path, operation: int) -> Iterator[bool]:
    """``flock`` on the folder itself (never replaced, so readers and the writer meet on one
    inode); yields whether it was taken (False only with LOCK_NB)."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
    try:
        try:
            fcntl.flock(fd, operation)
            held = True
        except BlockingIOError:
            held = False
        yield held
    finally:
        os.close(fd)
