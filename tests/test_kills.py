"""Every command that writes, killed with SIGKILL at random moments: nothing committed is lost,
nothing outside the folders it writes changes, and the next command — validate, then the same
command again — works or says in one ``error:`` line how to repair.

Each case runs once uninterrupted on a fresh copy of a small workspace, counting the file system
changes it makes (renames, replacements, deletions) and timing itself. Then, on another fresh
copy, it is killed at a moment drawn from a seeded generator: in even rounds at one of those
changes (a power cut at that point of a commit), in odd rounds after a delay within its running
time. ``DIPA_KILL_ROUNDS`` (default 1) sets the rounds per case; ``DIPA_KILL_SEED`` the seed.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.convert import mcap_import
from dipa_cli.convert.mcap_import import dipa_export_mapping
from dipa_cli.dataset import DipaDataset, layout, video
from dipa_cli.dataset.io_utils import read_parquet
from dipa_cli.dataset.storage import WriterLock
from dipa_cli.dataset.verify import verify
from dipa_cli.errors import DatasetError

ROUNDS = int(os.environ.get("DIPA_KILL_ROUNDS", "1"))
SEED = int(os.environ.get("DIPA_KILL_SEED", "0"))
FORMAT_1 = Path(__file__).parent / "data" / "format-1-before-pace"

# A dipa command that kills itself at its n-th file system change (0: never) and writes how many
# it made to COUNT_FILE when it exits.
CHILD = textwrap.dedent("""
    import os, sys
    sys.path.insert(0, {tests!r})
    from conftest import kill_at_file_change
    kill_at_file_change(int(os.environ["KILL_AT"]), count_file=os.environ["COUNT_FILE"])
    sys.argv[0] = "dipa"
    from dipa_cli.cli import main
    main()
""").format(tests=os.path.dirname(__file__))

REACH = ("--task", "reach", "--iter", 1, "--commit-every", 0)
LABEL_RULES = """\
cycle = ["reach", "press"]
[[modes]]
name = "reach"
manual = true
column = 0
[[modes]]
name = "press"
manual = false
column = 1
delta = { "delta.z" = -0.5 }
"""


@dataclass(frozen=True)
class Case:
    name: str
    args: tuple
    writes: tuple[str, ...]
    """What the command may change, relative to the workspace; everything else must stay as it was."""
    dataset: str | None = None
    """A dataset it writes in place: its committed episodes must survive."""
    dropped: tuple[int, ...] = ()
    """Episodes the command removes from ``dataset``."""
    fixed_by: str | None = None
    """The dataset is not valid before the command, which makes it valid (adopt, upgrade)."""
    adds: int = 0
    """Episodes the command appends to ``dataset``."""
    estimates: int | None = None
    """The Σ iteration the command estimates again: afterwards the old estimate or the new one."""


CASES = [
    Case("collect", ("collect", *REACH, "--episodes", 2, "--dataset", "ds"), ("ds",), "ds", adds=2),
    Case("collect a new dataset", ("collect", *REACH, "--episodes", 2, "--dataset", "new"), ("new",)),
    Case("camera collect", ("collect", *REACH, "--episodes", 2, "--dataset", "cam", "--camera", "overview",
                            "--camera-size", "32x32", "--camera-codec", "h264"), ("cam",), "cam", adds=2),
    Case("compact", ("dataset", "compact", "--dataset", "multi"), ("multi",), "multi"),
    Case("drop-episodes", ("dataset", "drop-episodes", "--dataset", "ds", "--episode-ids", "1"), ("ds",), "ds",
         dropped=(1,)),
    Case("update-disturbance", ("update-disturbance", "--dataset", "ds", "--iter", 1), ("ds",), "ds"),
    Case("update-disturbance --held-out again", ("update-disturbance", "--dataset", "held", "--iter", 1, "--held-out",
                                                 "--folds", 3), ("held",), "held", estimates=2),
    Case("evaluate", ("evaluate", "--dataset", "ds", "--iter", 1, "--test-episodes", 1, "--workers", 1),
         ("ds",), "ds"),
    Case("train", ("train", "--dataset", "ds", "--iter", 1, "--seeds", 1, "--epochs", 2, "--device", "cpu"),
         ("ds",), "ds"),
    Case("export-mcap", ("export-mcap", "--dataset", "ds", "--out", "out.mcap"), ("out.mcap",)),
    Case("import-mcap", ("import-mcap", "rec.mcap", "--dataset", "imp", "--iter", 1), ("imp",)),
    Case("adopt", ("dataset", "adopt", "--dataset", "plain", "--from", "ds"), ("plain",), "plain",
         fixed_by="adopt"),
    Case("label-modes", ("dataset", "label-modes", "plain", "--rules", "rules.toml", "--out", "labelled"),
         ("labelled",)),
    Case("upgrade", ("dataset", "upgrade", "--dataset", "old"), ("old",), "old", fixed_by="upgrade"),
    Case("run", ("run", "--task", "reach", "--methods", "bc", "--iterations", 1, "--episodes", 2, "--runs", 1,
                 "--test-episodes", 1, "--epochs", 1, "--workers", 1, "--stack", 1, "--out", "exp"), ("exp",)),
]


def invoke(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def spawn(ws: Path, args, kill_at: int = 0) -> subprocess.Popen:
    env = {**os.environ, "KILL_AT": str(kill_at), "COUNT_FILE": str(ws.parent / f"{ws.name}.count"),
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-c", CHILD, *map(str, args)], cwd=ws, env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    proc.wait(timeout=timeout)
    with_children(proc, signal.SIGKILL)  # what a power cut would stop too: encoders, workers
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def with_children(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


def one_error_line(code: int, err: str) -> bool:
    return code == 2 and err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err


def temporaries_of(ws: Path, targets: tuple[str, ...]) -> list[str]:
    """The temporaries a killed command leaves beside what it writes (``storage.tmp_name``,
    ``storage.new_folder``), which the next one sweeps."""
    return sorted(p.name for p in ws.iterdir()
                  if any(p.name.lstrip(".").startswith(f"{t}{layout.TMP_MARK}") for t in targets))


def digest(ws: Path, skip: tuple[str, ...]) -> dict[str, str]:
    """sha256 of every file of the workspace outside ``skip`` and their temporaries."""
    out, temporaries = {}, set(temporaries_of(ws, skip))
    for p in sorted(ws.rglob("*")):
        rel = p.relative_to(ws)
        if rel.parts[0] in skip or rel.parts[0] in temporaries or not p.is_file():
            continue
        out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def episodes_of(root: Path) -> list[str]:
    """One hash per committed episode: its frames and what ``meta/dipa.json`` records of it."""
    hashes = []
    for ep in DipaDataset.open(root).episodes():
        h = hashlib.sha256()
        for values in (ep.state, ep.action, ep.disturbance, ep.mode):
            h.update(np.ascontiguousarray(values).tobytes())
        h.update(repr((ep.iteration, ep.seed, ep.success, ep.operator_kind, ep.operator_id)).encode())
        hashes.append(h.hexdigest())
    return hashes


def sigmas_of(root: Path) -> dict:
    return {e["iteration"]: e for e in DipaDataset.open(root).meta["sigma_history"]}


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A reach dataset of one trained iteration (``ds``) and a copy with a held-out Σ estimate
    (``held``), its MCAP export, a camera dataset, a
    dataset of two data files (``multi``), a
    copy of ``ds`` as LeRobot's editing tools leave it (``plain``), a format 1 dataset and a
    sentinel folder."""
    ws = tmp_path_factory.mktemp("kills") / "template"
    ws.mkdir()
    for args in (("collect", *REACH, "--episodes", 3, "--dataset", ws / "ds"),
                 ("train", "--dataset", ws / "ds", "--iter", 1, "--seeds", 1, "--epochs", 2, "--device", "cpu"),
                 ("export-mcap", "--dataset", ws / "ds", "--out", ws / "rec.mcap"),
                 ("collect", *REACH, "--episodes", 1, "--dataset", ws / "cam", "--camera", "overview",
                  "--camera-size", "32x32", "--camera-codec", "h264"),
                 *[("collect", *REACH, "--episodes", 1, "--seed", seed, "--dataset", ws / "multi") for seed in (1, 2)]):
        code, _, err = invoke(*args)
        assert code == 0, (args, err)
    shutil.copytree(ws / "ds", ws / "held")
    code, _, err = invoke("update-disturbance", "--dataset", ws / "held", "--iter", 1, "--held-out", "--folds", 2)
    assert code == 0, err  # a cross-fitting folder that the case's estimate replaces
    shutil.copytree(ws / "ds", ws / "plain", ignore=shutil.ignore_patterns("dipa", ".dipa.lock"))
    (ws / "plain/meta/dipa.json").unlink()
    (ws / "plain/meta/manifest.json").unlink()
    shutil.copytree(FORMAT_1, ws / "old")
    (ws / "rules.toml").write_text(LABEL_RULES)
    (ws / "sentinel").mkdir()
    (ws / "sentinel/notes.txt").write_text("keep me\n")
    return ws


def fresh(template: Path, tmp_path: Path, name: str) -> Path:
    ws = tmp_path / name
    shutil.copytree(template, ws, symlinks=True)
    return ws


def committed(ws: Path, case: Case) -> dict:
    if case.dataset is None or case.fixed_by:
        return {}
    root = ws / case.dataset
    return {"episodes": episodes_of(root), "sigmas": sigmas_of(root)}


def check_after(ws: Path, case: Case, before: dict, outside: dict, runs: int) -> str:
    """What a killed (or finished) command left: the same outside its folders, each folder it
    writes valid (or absent, when it makes it anew), every committed episode and Σ kept, at most
    the episodes of ``runs`` calls added. Returns
    how the dataset came out: "unchanged", "changed" or "absent"."""
    assert digest(ws, case.writes) == outside, "a file outside the command's folders changed"
    for rel in case.writes:
        target = ws / rel
        if rel.endswith(".mcap"):
            continue  # a recording: written whole or not at all, checked by the command that reads it
        if not target.exists():
            assert case.dataset is None, f"{rel} is gone"
            return "absent"
        if case.dataset is None and not (target / layout.INFO).exists() and (target / layout.LOCK).exists():
            code, out, err = invoke("dataset", "validate", "--dataset", target)  # a creation killed
            assert one_error_line(code, err) and "creation was interrupted" in err, err
            return "absent"
        datasets = [target] if (target / "meta").exists() else [p.parents[1] for p in target.rglob("meta/info.json")]
        for root in datasets:
            code, out, err = invoke("dataset", "validate", "--dataset", root)
            if case.fixed_by and code == 2:  # not made valid yet: validate says so in one line
                assert one_error_line(code, err), err
                return "unchanged"
            assert code == 0, (root, out, err)
            assert verify(root).problems == [], root
    if not before:
        return "changed"
    root = ws / case.dataset
    after = episodes_of(root)
    if case.adds:
        assert after[:len(before["episodes"])] == before["episodes"], "a committed episode changed"
        assert len(after) <= len(before["episodes"]) + runs * case.adds
    else:
        outcomes = [before["episodes"]]  # the command not done, done once, ... ``runs`` times
        for _ in range(runs if case.dropped else 0):
            outcomes.append([h for i, h in enumerate(outcomes[-1]) if i not in case.dropped])
        assert after in outcomes, "a committed episode changed or went"
    sigmas = sigmas_of(root)
    kept = {k: v for k, v in before["sigmas"].items() if k != case.estimates}
    assert {k: v for k, v in sigmas.items() if k in kept} == kept
    if case.estimates is not None:
        assert case.estimates in sigmas  # the old estimate or the new one, never none
    return "unchanged" if after == before["episodes"] else "changed"


def run_to_the_end(ws: Path, case: Case) -> tuple[int, str]:
    return finish(spawn(ws, case.args))


def kill_round(ws: Path, case: Case, rng: np.random.Generator, changes: int, seconds: float, by_change: bool):
    """Run ``case`` on ``ws`` and kill it (at a drawn file system change, or after a drawn
    delay); returns whether the kill came before the command ended."""
    if by_change:
        proc = spawn(ws, case.args, kill_at=int(rng.integers(1, changes + 1)))
        code, _ = finish(proc)
    else:
        proc = spawn(ws, case.args)
        try:
            proc.wait(timeout=float(rng.uniform(0, seconds)))
        except subprocess.TimeoutExpired:
            with_children(proc, signal.SIGKILL)
        code, _ = finish(proc)
    return code == -signal.SIGKILL


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_killed_at_random_moments_then_validate_and_run_again(template, tmp_path, case):
    ws = fresh(template, tmp_path, "calibrate")
    started = time.monotonic()
    code, err = run_to_the_end(ws, case)
    seconds = time.monotonic() - started
    assert code == 0, err
    changes = int((tmp_path / "calibrate.count").read_text())
    assert changes > 0
    rng = np.random.default_rng([SEED, CASES.index(case)])
    kills = 0
    for round_ in range(ROUNDS):
        ws = fresh(template, tmp_path, f"round-{round_}")
        before, outside = committed(ws, case), digest(ws, case.writes)
        kills += kill_round(ws, case, rng, changes, seconds, by_change=round_ % 2 == 0)
        check_after(ws, case, before, outside, runs=1)
        code, err = run_to_the_end(ws, case)  # the same command again
        assert code == 0 or (one_error_line(code, err) and not case.fixed_by), err
        check_after(ws, case, before, outside, runs=2)
        if code == 0:
            assert temporaries_of(ws, case.writes) == [], "the next command left the killed one's temporaries"
        shutil.rmtree(ws)
    print(f"{case.name}: {ROUNDS} rounds, {kills} killed before the end, {changes} file system changes")


# Two writers at once ---------------------------------------------------------------------------

def collect_args(root: Path, seed: int, episodes: int = 3) -> list[str]:
    return [sys.executable, "-m", "dipa_cli", "collect", *map(str, REACH), "--episodes", str(episodes),
            "--seed", str(seed), "--dataset", str(root)]


def test_a_collect_that_finds_another_creating_the_dataset_leaves_it_alone(tmp_path):
    """What the second of two collects started on a new folder at once meets: the first holds the
    writer lock and has staged its first commit. It is refused in one line naming the first, which
    it does not delete (it once took the folder for its own and removed it)."""
    root = tmp_path / "new"
    (root / "meta").mkdir(parents=True)
    lock = WriterLock(root)
    lock.acquire()
    staged = root / "meta" / f"info.json{layout.TMP_MARK}{os.getpid()}-0000abcd"
    staged.write_text("{}")
    try:
        code, _, err = invoke("collect", *REACH, "--episodes", 1, "--dataset", root)
        assert one_error_line(code, err) and "is being written by process" in err, err
        assert staged.exists() and (root / layout.LOCK).exists()
    finally:
        lock.release()


def test_two_collects_at_once_lose_nothing(tmp_path):
    """Two collects started together, on a new folder and then on the dataset it became: one
    records and the other is refused in one line (or both record, one after the other); the
    dataset holds every episode of each that succeeded."""
    for round_ in range(max(2, ROUNDS)):
        root = tmp_path / f"round-{round_}" / "ds"
        root.parent.mkdir()
        recorded = 0
        for step in range(2):
            procs = [subprocess.Popen(collect_args(root, 2 * step + i), stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, text=True) for i in range(2)]
            results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
            assert any(code == 0 for code, _ in results), results
            for code, err in results:
                assert code == 0 or (one_error_line(code, err) and "is being written by" in err), err
            recorded += 3 * sum(code == 0 for code, _ in results)
            code, out, err = invoke("dataset", "validate", "--dataset", root)
            assert code == 0, (out, err)
            assert DipaDataset.open(root).num_episodes == recorded


# A link swapped in between a check and the use ------------------------------------------------

SWAPPER = textwrap.dedent("""
    import os, sys
    path, genuine, outside, stop = sys.argv[1:]
    link, copy = path + ".swap-link", path + ".swap-file"
    while not os.path.exists(stop):
        os.symlink(outside, link)
        os.replace(link, path)
        os.link(genuine, copy)
        os.replace(copy, path)
""")


def read_while_swapped(path: Path, outside: Path, read, enough: int = 10, timeout: float = 60) -> tuple[list, int]:
    """Call ``read()`` over and over while another process replaces ``path`` by a link to
    ``outside`` and back as fast as it can, until ``enough`` reads found each (or ``timeout``);
    returns what the reads returned and how many were refused for the link."""
    genuine = path.parent.parent / f"genuine-{path.name}"  # outside the dataset's folders that are read
    stop = path.parent.parent / "stop-swapping"
    os.link(path, genuine)
    swapper = subprocess.Popen([sys.executable, "-c", SWAPPER, str(path), str(genuine), str(outside), str(stop)])
    results, refused = [], 0
    deadline = time.monotonic() + timeout
    try:
        while (len(results) < enough or refused < enough) and time.monotonic() < deadline:
            try:
                results.append(read())
            except DatasetError as err:
                assert "symbolic link" in str(err) or "is missing" in str(err), err
                refused += 1
    finally:
        stop.touch()
        swapper.wait()
        os.replace(genuine, path)
    return results, refused


def outside_copy(source: Path, tmp_path: Path, change) -> Path:
    """A file of the same kind as ``source`` with other content, outside the dataset."""
    outside = tmp_path / "outside" / source.name
    outside.parent.mkdir(exist_ok=True)
    change(source, outside)
    return outside


def test_a_data_file_swapped_for_a_link_after_its_check_is_never_read_through(template, tmp_path):
    """A reader opens a data file once and checks the opened file: a link put in its place
    after a check by name cannot make it read a file outside the dataset (it once checked the
    name, then opened the name again)."""
    root = fresh(template, tmp_path, "ws") / "ds"
    path = root / "data/chunk-000/file-000.parquet"
    genuine = pq.read_table(path)

    def scaled(source, outside):
        table = pq.read_table(source)
        column = table.schema.get_field_index("index")
        pq.write_table(table.set_column(column, "index", pa.array(np.arange(table.num_rows) + 10**6)), outside)

    outside = outside_copy(path, tmp_path, scaled)
    results, refused = read_while_swapped(path, outside, lambda: read_parquet(path))
    assert results and refused, (len(results), refused)  # both sides of the swap were met
    assert all(table.equals(genuine) for table in results), "a read went through the link"


def test_a_video_swapped_for_a_link_after_its_check_is_never_read_through(template, tmp_path):
    root = fresh(template, tmp_path, "ws") / "cam"
    (path,) = (root / "videos").rglob("*.mp4")
    outside = outside_copy(path, tmp_path, lambda source, out: shutil.copy(
        tmp_path / "ws/rec.mcap", out))  # not a video: a read through the link fails as unreadable
    results, refused = read_while_swapped(path, outside, lambda: video.probe(path, "the test"))
    assert results and refused, (len(results), refused)
    assert set(results) == {video.probe(path, "the test")}


def test_a_recording_swapped_for_a_link_after_its_check_is_never_read_through(template, tmp_path):
    ws = fresh(template, tmp_path, "ws")
    (ws / "in").mkdir()
    path = ws / "in/rec.mcap"
    shutil.copy(ws / "rec.mcap", path)
    outside = outside_copy(path, tmp_path, lambda source, out: out.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64))
    topic = dipa_export_mapping().topics[0]

    def messages() -> int:
        return len(mcap_import._read(path, lambda metadata: dipa_export_mapping())[0][topic])

    results, refused = read_while_swapped(path, outside, messages)
    assert results and refused, (len(results), refused)
    assert set(results) == {messages()}


# update-disturbance --held-out, killed right after its new cross-fitting folder took the old one's
# place and before the manifest lists it: the moment the drawn kills above seldom hit.
AFTER_CROSSFIT = textwrap.dedent("""
    import os, signal, sys
    rename = os.rename
    def rename_then_die(src, dst, *args, **kwargs):
        rename(src, dst, *args, **kwargs)
        if str(dst).endswith(os.sep + "crossfit"):
            os.kill(os.getpid(), signal.SIGKILL)
    os.rename = rename_then_die
    sys.argv[0] = "dipa"
    from dipa_cli.cli import main
    main()
""")


def test_a_held_out_estimate_killed_once_its_folder_is_in_place_leaves_a_dataset_that_verifies(template, tmp_path):
    ws = fresh(template, tmp_path, "ws")
    # three folds where the template's estimate had two: other fold systems replace the old ones
    args = ("update-disturbance", "--dataset", ws / "held", "--iter", 1, "--held-out", "--folds", 3)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", AFTER_CROSSFIT, *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=300, start_new_session=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    report = verify(ws / "held")
    assert report.problems == [] and any("cross-fitting folder" in note for note in report.notes)
    code, _, err = invoke(*args)  # run again: it records the folder
    assert code == 0, err
    report = verify(ws / "held")
    assert report.problems == [] and not any("cross-fitting folder" in note for note in report.notes)
