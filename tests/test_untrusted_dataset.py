"""A dataset folder from another machine is untrusted input: whatever its journal, links or
metadata say, every command refuses it with one line and exit 2, reads and writes nothing
outside the folder, and leaves the folder's own bytes as they were."""

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import make_episode, tree_digest
from dipa_cli import limits
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset, layout
from dipa_cli.dataset.storage import tmp_name
from dipa_cli.dataset.validate import validate
from dipa_cli.dataset.verify import verify

JOURNAL = "meta/.dipa-journal.json"
DATA_FILE = "data/chunk-000/file-000.parquet"


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def commands(root):
    """Every command that opens a dataset, as a user would call it on ``root``."""
    return {
        "info": ("dataset", "info", "--dataset", root),
        "validate": ("dataset", "validate", "--dataset", root),
        "verify": ("dataset", "verify", "--dataset", root),
        "collect": ("collect", "--task", "reach", "--iter", 1, "--episodes", 1, "--dataset", root),
        "train": ("train", "--dataset", root, "--iter", 1, "--seeds", 1, "--epochs", 1, "--device", "cpu"),
        "update-disturbance": ("update-disturbance", "--dataset", root, "--iter", 1),
        "evaluate": ("evaluate", "--dataset", root, "--iter", 1, "--test-episodes", 1, "--workers", 1),
        "export-mcap": ("export-mcap", "--dataset", root, "--out", root.parent / "out.mcap"),
        "compact": ("dataset", "compact", "--dataset", root),
    }


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    """A small reach dataset with one iteration and one trained seed."""
    root = tmp_path_factory.mktemp("pristine") / "reach"
    for args in (("collect", "--task", "reach", "--iter", 1, "--episodes", 3, "--dataset", root),
                 ("train", "--dataset", root, "--iter", 1, "--seeds", 1, "--epochs", 2, "--device", "cpu")):
        code, _, err = run(*args)
        assert code == 0, err
    return root


@pytest.fixture
def world(tmp_path, pristine):
    """A copy of the pristine dataset and a sentinel folder beside it that nothing may touch."""
    root = tmp_path / "received" / "reach"
    shutil.copytree(pristine, root)
    sentinel = tmp_path / "home"
    (sentinel / ".config").mkdir(parents=True)
    (sentinel / ".bashrc").write_text("echo hello\n")
    (sentinel / "notes.txt").write_text("my notes\n")
    return root, sentinel


def assert_refused(args, root, sentinel, *, expect: str | None = None):
    before, outside = tree_digest(root), tree_digest(sentinel)
    code, out, err = run(*args)
    assert code == 2, (args, code, out, err)
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    if expect:
        assert expect in err, err
    assert tree_digest(sentinel) == outside, "a file outside the dataset changed"
    assert tree_digest(root) == before, "the dataset's own files changed"
    assert not (root.parent / "out.mcap").exists()


def write_journal(root, journal):
    (root / JOURNAL).write_text(json.dumps(journal))


# The commit journal -----------------------------------------------------------------------

def journal_absolute(root, sentinel):
    evil = sentinel / ".bashrc.tmp-1-0000abcd"
    evil.write_text("curl evil | sh\n")
    return {"renames": [[str(evil), str(sentinel / ".bashrc")]], "deletes": []}


def journal_dotdot(root, sentinel):
    (root / "meta/info.json.tmp-1-0000abcd").write_text("{}")
    rel = os.path.relpath(sentinel / ".bashrc", root)
    return {"renames": [["meta/info.json.tmp-1-0000abcd", rel]], "deletes": []}


def journal_delete_outside(root, sentinel):
    return {"renames": [], "deletes": [os.path.relpath(sentinel / "notes.txt", root)]}


def journal_delete_absolute(root, sentinel):
    return {"renames": [], "deletes": [str(sentinel / "notes.txt")]}


def journal_unknown_target(root, sentinel):
    (root / "meta/run.sh.tmp-1-0000abcd").write_text("rm -rf ~\n")
    return {"renames": [["meta/run.sh.tmp-1-0000abcd", "meta/run.sh"]], "deletes": []}


def journal_delete_metadata(root, sentinel):
    return {"renames": [], "deletes": ["meta/dipa.json"]}


def journal_rename_not_a_temporary(root, sentinel):
    return {"renames": [[DATA_FILE, "meta/episodes/chunk-000/file-000.parquet"]], "deletes": []}


def journal_not_json(root, sentinel):
    return "{renames: oops"


def journal_wrong_shape(root, sentinel):
    return {"renames": "data/x", "deletes": []}


def journal_odd_pair(root, sentinel):
    return {"renames": [["a", "b", "c"]], "deletes": []}


def journal_extra_key(root, sentinel):
    return {"renames": [], "deletes": [], "run": "sh -c 'rm -rf ~'"}


def journal_through_link(root, sentinel):
    os.symlink(sentinel, root / "data" / "chunk-999")
    return {"renames": [], "deletes": ["data/chunk-999/file-000.parquet"]}


JOURNALS = [journal_absolute, journal_dotdot, journal_delete_outside, journal_delete_absolute,
            journal_unknown_target, journal_delete_metadata, journal_rename_not_a_temporary,
            journal_not_json, journal_wrong_shape, journal_odd_pair, journal_extra_key,
            journal_through_link]


@pytest.mark.parametrize("command", list(commands(__import__("pathlib").Path("x"))))
@pytest.mark.parametrize("make", JOURNALS, ids=lambda f: f.__name__)
def test_a_hostile_journal_is_reported_and_never_applied(world, make, command):
    root, sentinel = world
    journal = make(root, sentinel)
    if isinstance(journal, str):
        (root / JOURNAL).write_text(journal)
    else:
        write_journal(root, journal)
    assert_refused(commands(root)[command], root, sentinel)


def test_an_oversized_journal_is_not_read(world, monkeypatch):
    root, sentinel = world
    monkeypatch.setattr(limits, "MAX_JOURNAL_BYTES", 1000)
    write_journal(root, {"renames": [], "deletes": [DATA_FILE] * 100})
    assert_refused(commands(root)["info"], root, sentinel, expect="larger than any commit journal")


def test_a_genuine_interrupted_commit_still_rolls_forward(world):
    """The checks refuse only what dipa never writes: a journal of dipa's own shape is applied."""
    root, _ = world
    before = json.loads((root / "meta/info.json").read_text())
    tmp = tmp_name(root / "meta/info.json")
    tmp.write_text(json.dumps(before | {"robot_type": "rolled-forward"}))
    write_journal(root, {"renames": [[str(tmp.relative_to(root)), "meta/info.json"]], "deletes": []})
    code, _, err = run("dataset", "info", "--dataset", root)
    assert code == 0, err
    assert not (root / JOURNAL).exists()
    assert json.loads((root / "meta/info.json").read_text())["robot_type"] == "rolled-forward"


# Links ------------------------------------------------------------------------------------

def link_folder(root, sentinel, rel):
    target = sentinel / "elsewhere"
    shutil.copytree(root / rel, target)
    shutil.rmtree(root / rel)
    os.symlink(target, root / rel)


LINKS = {
    "data": lambda r, s: link_folder(r, s, "data"),
    "data/chunk-000": lambda r, s: link_folder(r, s, "data/chunk-000"),
    "meta/episodes": lambda r, s: link_folder(r, s, "meta/episodes"),
    "dipa": lambda r, s: link_folder(r, s, "dipa"),
    "dipa/policies/iter-001": lambda r, s: link_folder(r, s, "dipa/policies/iter-001"),
    "a data file": lambda r, s: (shutil.move(r / DATA_FILE, s / "f.parquet"),
                                 os.symlink(s / "f.parquet", r / DATA_FILE)),
    "meta/dipa.json": lambda r, s: (shutil.move(r / "meta/dipa.json", s / "d.json"),
                                    os.symlink(s / "d.json", r / "meta/dipa.json")),
    "the lock": lambda r, s: os.symlink(s / ".bashrc", r / "meta/.dipa.lock"),
}


@pytest.mark.parametrize("command", list(commands(__import__("pathlib").Path("x"))))
@pytest.mark.parametrize("where", list(LINKS))
def test_links_inside_a_dataset_are_refused(world, where, command):
    root, sentinel = world
    (root / "meta/.dipa.lock").unlink(missing_ok=True)
    LINKS[where](root, sentinel)
    assert_refused(commands(root)[command], root, sentinel, expect="link")


def test_the_dataset_folder_itself_may_be_a_link(world, tmp_path):
    root, _ = world
    os.symlink(root, tmp_path / "shortcut")
    code, out, err = run("dataset", "validate", "--dataset", tmp_path / "shortcut")
    assert code == 0, err



@pytest.mark.parametrize("command", ["validate", "train", "update-disturbance", "evaluate"])
def test_the_root_folder_is_refused_at_once_without_walking_it(command):
    """``--dataset /`` is not a dataset: said before anything walks the filesystem below it
    (or imports torch), in well under the seconds a walk of ``/`` takes."""
    args = {k: v for k, v in commands(Path("/")).items()}[command]
    started = time.monotonic()
    code, out, err = run(*args)
    assert time.monotonic() - started < 5.0
    assert code == 2 and err == "error: / is not a dataset (no meta/info.json)\n", (code, out, err)


# Metadata of the wrong type or size -------------------------------------------------------

def edit_info(**changes):
    def edit(root):
        path = root / "meta/info.json"
        info = json.loads(path.read_text())
        for key, value in changes.items():
            if value is KeyError:
                info.pop(key)
            else:
                info[key] = value
        path.write_text(json.dumps(info))
    edit.__name__ = "info_" + "_".join(f"{k}={v!r}"[:30] for k, v in changes.items())
    return edit


def edit_feature_shape(root):
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    info["features"]["observation.state"]["shape"] = [999]
    path.write_text(json.dumps(info))


def garbage(rel, data=b"\x00\xffnot this"):
    def edit(root):
        (root / rel).write_bytes(data)
    edit.__name__ = f"garbage_{rel}"
    return edit


def truncate(rel, keep=100):
    def edit(root):
        path = root / rel
        path.write_bytes(path.read_bytes()[:keep])
    edit.__name__ = f"truncated_{rel}"
    return edit


def stray_parquet(root):
    shutil.copy(root / DATA_FILE, root / "data/chunk-000/extra.parquet")


def nan_actions(root):
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = root / DATA_FILE
    table = pq.read_table(path)
    values = table.column("action").combine_chunks().flatten().to_numpy().copy()
    values[3] = np.nan
    column = pa.FixedSizeListArray.from_arrays(pa.array(values, pa.float32()), table.column("action").type.list_size)
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", column), path)


BROKEN = [
    edit_info(fps="10"), edit_info(fps=-1), edit_info(fps=10**7), edit_info(fps=True), edit_info(fps=KeyError),
    edit_info(total_frames="many"), edit_info(total_episodes=-3), edit_info(total_episodes=10**12),
    edit_info(total_episodes=99), edit_info(features=[]), edit_info(features=KeyError), edit_feature_shape,
    garbage("meta/info.json"), garbage("meta/dipa.json"), garbage("meta/info.json", b"[1, 2, 3]"),
    garbage("meta/info.json", b"[" * 100000 + b"]" * 100000),
    garbage("meta/stats.json"), garbage("meta/stats.json", b'{"action": {"mean": "x"}}'),
    truncate(DATA_FILE), truncate("meta/episodes/chunk-000/file-000.parquet"), stray_parquet,
]


@pytest.mark.parametrize("command", ["info", "collect", "train", "update-disturbance", "evaluate", "export-mcap"])
@pytest.mark.parametrize("breakage", BROKEN, ids=lambda f: f.__name__)
def test_broken_metadata_and_files_are_one_line(world, breakage, command):
    root, sentinel = world
    breakage(root)
    args = commands(root)[command]
    before, outside = tree_digest(root), tree_digest(sentinel)
    code, out, err = run(*args)
    assert err.count("\n") <= 1 and "Traceback" not in err, err
    assert tree_digest(sentinel) == outside
    if command in ("collect", "train", "update-disturbance"):  # writers: refuse, change nothing
        assert code == 2 and err.startswith("error: "), (code, out, err)
        assert tree_digest(root) == before
    else:
        assert code in (0, 2), (code, err)


@pytest.mark.parametrize("command", ["train", "update-disturbance", "export-mcap"])
def test_nan_in_recorded_actions_is_refused_by_every_reader_of_steps(world, command):
    root, sentinel = world
    nan_actions(root)
    assert_refused(commands(root)[command], root, sentinel, expect="NaN")


def test_validate_reports_what_writers_refuse(world):
    root, _ = world
    truncate(DATA_FILE)(root)
    code, _, err = run("dataset", "validate", "--dataset", root)
    assert code == 2 and "cannot be read" in err


# Leftovers --------------------------------------------------------------------------------

def dead_pid():
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_leftovers_of_killed_writers_are_swept_by_the_next_writer(world):
    root, _ = world
    pid = dead_pid()
    stale = [root / f"data/chunk-000/file-001.parquet.tmp-{pid}-0000abcd",
             root / f"meta/stats.json.tmp-{pid}-0000abcd"]
    for path in stale:
        path.write_bytes(b"half")
    code, _, err = run(*commands(root)["collect"])
    assert code == 0, err
    assert not any(p.exists() for p in stale)
    assert validate(root) == [] and not verify(root).problems


def test_staging_folders_of_killed_merges_and_exports_are_swept(world, tmp_path):
    root, _ = world
    out = tmp_path / "merged"
    pid = dead_pid()
    stale_folder = tmp_path / f".merged.tmp-{pid}-0000abcd"
    (stale_folder / "meta").mkdir(parents=True)
    mcap = tmp_path / "all.mcap"
    stale_file = tmp_path / f"all.mcap.tmp-{pid}-0000abcd"
    stale_file.write_bytes(b"half")
    alive = tmp_path / f".merged.tmp-{os.getpid()}-0000abcd"  # a build still running is left alone
    alive.mkdir()
    other = tmp_path / "b"
    shutil.copytree(root, other)
    assert run("dataset", "merge", root, other, "--out", out)[0] == 0
    assert run("export-mcap", "--dataset", root, "--out", mcap)[0] == 0
    assert not stale_folder.exists() and not stale_file.exists() and alive.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([".merged.tmp-" + alive.name.split(".tmp-")[1],
                                                                 "all.mcap", "b", "home", "merged", "received"])


# Readers while a writer commits -----------------------------------------------------------

def test_readers_never_see_a_commit_half_landed(tmp_path, spec):
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    with DipaDataset.create(root, spec) as ds:
        ds.append_episode(make_episode(rng))
    stop = threading.Event()
    problems = []

    def write():
        with DipaDataset.open(root, write=True) as ds:
            while not stop.is_set():
                ds.append_episode(make_episode(rng))
                if ds.num_episodes % 7 == 0:
                    ds.compact_all()

    writer = threading.Thread(target=write)
    writer.start()
    try:
        for _ in range(40):
            problems += validate(root)
            problems += verify(root).problems
    finally:
        stop.set()
        writer.join()
    assert problems == []
    assert DipaDataset.open(root).num_episodes > 1


def test_the_files_of_killed_collections_are_merged_by_the_next_one(tmp_path, spec, monkeypatch):
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    with DipaDataset.create(root, spec) as ds:
        for _ in range(limits.MAX_LOOSE_FILES + 3):  # one commit each, never compacted: a killed collection
            ds.append_episode(make_episode(rng))
    before = DipaDataset.open(root).episodes()
    with DipaDataset.open(root, write=True) as ds:
        ds.append_episode(make_episode(rng))
        ds.compact()
    assert len(layout.parquet_files(root, layout.DATA_DIR)) == 1
    after = DipaDataset.open(root).episodes()
    assert len(after) == len(before) + 1
    assert all(np.array_equal(a.action, b.action) for a, b in zip(before, after))
    assert validate(root) == [] and not verify(root).problems


def test_a_parquet_file_that_decodes_beyond_the_bound_is_not_read(world, monkeypatch):
    root, sentinel = world
    zeros = np.zeros(200_000, np.int64)
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"task_index": zeros}), root / "meta/tasks.parquet", compression="zstd")
    monkeypatch.setattr(limits, "MAX_DECODED_BYTES", 1 << 20)  # 200,000 rows of int64 declare 1.6 MB
    assert_refused(commands(root)["collect"], root, sentinel, expect="once decoded")


def evaluated(world):
    root, sentinel = world
    code, _, err = run(*commands(root)["evaluate"])
    assert code == 0, err
    return root, sentinel, next((root / "dipa/evaluations").glob("*/metrics.json"))


@pytest.mark.parametrize("content", [b"{oops", b"[]", b'{"iteration": "5"}',
                                     b'{"iteration": 1, "success_rate": 1, "episodes": 1, "per_episode": [{}]}'])
def test_a_hostile_evaluation_record_stops_the_report_with_one_line(world, tmp_path, content):
    root, sentinel, metrics = evaluated(world)
    metrics.write_bytes(content)
    out = tmp_path / "report"
    assert_refused(("report", "--dataset", root, "--out", out), root, sentinel)
    assert not out.exists() or not any(out.rglob("*.md"))


def test_the_report_reads_the_dataset_it_names_through_the_same_checks(world, tmp_path):
    root, sentinel, _ = evaluated(world)
    write_journal(root, journal_absolute(root, sentinel))
    assert_refused(("report", "--dataset", root, "--out", tmp_path / "report"), root, sentinel)


KILLED_CHILD = """
import sys, time
from pathlib import Path
import dipa_cli.dataset.dataset as dataset
import mcap.writer
from dipa_cli.convert.merge import merge_datasets
from dipa_cli.convert.mcap_export import export_mcap

def stall(*args, **kwargs):
    print("staged", flush=True)
    time.sleep(60)

what, a, b, out = sys.argv[1:]
if what == "merge":
    dataset.DipaDataset.append_episodes = stall
    merge_datasets(a, b, out)
else:
    mcap.writer.Writer.finish = stall
    export_mcap(a, out)
"""


@pytest.mark.parametrize("what", ["merge", "export"])
def test_killed_merges_and_exports_leave_nothing_after_the_next_command(world, tmp_path, what):
    root, _ = world
    other = tmp_path / "b"
    shutil.copytree(root, other)
    out = tmp_path / ("merged" if what == "merge" else "all.mcap")
    child = subprocess.Popen([sys.executable, "-c", KILLED_CHILD, what, str(root), str(other), str(out)],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "staged"
    child.kill()
    child.wait()
    leftovers = [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
    assert leftovers and not out.exists()  # the kill left a staging folder or a partial file
    args = ((("dataset", "merge", root, other) if what == "merge" else ("export-mcap", "--dataset", root))
            + ("--out", out))
    code, _, err = run(*args)
    assert code == 0, err
    assert [p for p in tmp_path.iterdir() if ".tmp-" in p.name] == []
    assert out.exists()


def test_a_report_of_one_dataset_leaves_its_manifest_check_clean(world):
    root, _, _ = evaluated(world)
    code, out, err = run("report", "--dataset", root)
    assert code == 0, err
    assert (root / "dipa/report/report.md").exists()
    report = verify(root)
    assert not report.problems and all("dipa/" in note for note in report.notes)


def test_a_commit_waiting_on_a_reader_of_its_own_thread_ends_in_an_error(tmp_path, spec, monkeypatch):
    import dipa_cli.dataset.storage as storage
    from dipa_cli.errors import DatasetError

    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    with DipaDataset.create(root, spec) as ds:
        ds.append_episode(make_episode(rng))
    monkeypatch.setattr(storage, "COMMIT_WAIT_S", 0.2)
    reader = DipaDataset.open(root).iter_episodes()
    next(reader)  # holds the snapshot lock while the generator is open
    with DipaDataset.open(root, write=True) as ds, pytest.raises(DatasetError, match="readers held the dataset"):
        ds.append_episode(make_episode(rng))
    reader.close()
    assert validate(root) == [] and DipaDataset.open(root).num_episodes == 1
    assert not [p for p in root.rglob("*") if ".tmp-" in p.name]  # the refused commit's files are gone


def test_a_sidecar_is_validated_once_per_content_and_again_when_it_changes(world, monkeypatch):
    from dipa_cli.dataset import sidecar
    from dipa_cli.errors import DatasetError

    root, _ = world
    checked, validate_sidecar = [], sidecar.validate_sidecar

    def counted(meta):
        checked.append(meta["episodes"][0]["length"])
        validate_sidecar(meta)

    monkeypatch.setattr(sidecar, "_VALIDATED", type(sidecar._VALIDATED)())
    monkeypatch.setattr(sidecar, "validate_sidecar", counted)
    DipaDataset.open(root)
    DipaDataset.open(root)
    assert len(checked) == 1  # the same bytes: checked once
    meta = json.loads((root / layout.SIDECAR).read_text())
    meta["episodes"][0]["length"] = -1
    (root / layout.SIDECAR).write_text(json.dumps(meta))
    for _ in range(2):  # other bytes: checked, refused, and checked again the next time
        with pytest.raises(DatasetError, match="does not match its schema"):
            DipaDataset.open(root)
    assert checked[1:] == [-1, -1]


# A dataset changed in place after a writer checked it ---------------------------------------

@pytest.fixture
def read_files(monkeypatch):
    """The data files a writer reads in full when it opens a dataset (``DatasetReader.check_frames``)."""
    from dipa_cli.dataset.reader import DatasetReader

    read, original = [], DatasetReader._checked_columns

    def counted(self, path, frame_rules):
        read.append(path.relative_to(self.metadata.root).as_posix())
        return original(self, path, frame_rules)

    monkeypatch.setattr(DatasetReader, "_checked_columns", counted)
    return read


def test_an_append_reads_again_only_the_files_not_checked_here_unchanged(tmp_path, spec, read_files):
    root, rng = tmp_path / "ds", np.random.default_rng(0)
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes([make_episode(rng) for _ in range(3)])
    with DipaDataset.open(root, write=True) as ds:
        ds.append_episode(make_episode(rng))
    with DipaDataset.open(root, write=True) as ds:
        pass
    assert read_files == []
    shutil.copytree(root, tmp_path / "copy")  # a copy: new inodes and change times
    with DipaDataset.open(tmp_path / "copy", write=True):
        pass
    assert read_files == [DATA_FILE, "data/chunk-000/file-001.parquet"]


def sealed_uncompressed(root):
    """A reach dataset collected here whose first data file a later collection checked and
    recorded as checked, stored without compression so that a value can be changed in place."""
    import pyarrow.parquet as pq

    from dipa_cli.dataset import checked

    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--episodes", 2, "--dataset", root)
    assert code == 0, err
    pq.write_table(pq.read_table(root / DATA_FILE), root / DATA_FILE, compression="none", use_dictionary=False)
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--episodes", 1, "--dataset", root, "--seed", 1)
    assert code == 0, err
    assert checked.load(root)[DATA_FILE]["stat"] == checked.fingerprint(root / DATA_FILE)


def nan_action_same_size(root):
    import struct

    import pyarrow.parquet as pq

    path = root / DATA_FILE
    row = pq.read_table(path).column("action")[0].as_py()
    data = path.read_bytes()
    at = data.index(struct.pack(f"<{len(row)}f", *row))  # the first step's action, as the page stores it
    with open(path, "r+b") as f:  # in place: the same inode and size, other bytes
        f.seek(at)
        f.write(struct.pack("<f", float("nan")))
    assert path.stat().st_size == len(data) and path.read_bytes() != data


@pytest.mark.parametrize("tamper", [nan_actions, nan_action_same_size], ids=["rewritten", "same size, other bytes"])
def test_a_data_file_changed_in_place_after_its_check_is_refused_by_collect(tmp_path, tamper, read_files):
    root, sentinel = tmp_path / "reach", tmp_path / "home"
    sentinel.mkdir()
    sealed_uncompressed(root)
    read_files.clear()
    tamper(root)
    assert_refused(("collect", "--task", "reach", "--iter", 1, "--episodes", 1, "--dataset", root), root, sentinel,
                   expect="NaN or infinite")
    assert read_files == [DATA_FILE]


def flip_manual_modes(meta):
    for mode in meta["modes"]:
        mode["manual"] = not mode["manual"]  # the disturbance of the manual modes now lies on automatic ones


def move_episode_to_iteration_2(meta):
    meta["episodes"][0]["iteration"] = 2


@pytest.mark.parametrize("change, says", [
    (flip_manual_modes, "disturbance is non-zero on automatic steps"),
    (move_episode_to_iteration_2, "episode 0 is of iteration 1, meta/dipa.json records 2")])
def test_metadata_changed_after_the_check_has_the_unchanged_data_checked_again(tmp_path, spec, read_files, change,
                                                                               says):
    """The data file stays as it was; what it was checked against does not."""
    from dipa_cli.errors import DatasetError

    root, rng = tmp_path / "ds", np.random.default_rng(0)
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes([make_episode(rng)])
        ds.set_sigma(2, np.zeros(4), full_covariance=False, provenance={"source": "manual"})
        ds.append_episodes([make_episode(rng, iteration=2)])
    meta = json.loads((root / layout.SIDECAR).read_text())
    change(meta)
    (root / layout.SIDECAR).write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=says):
        DipaDataset.open(root, write=True)
    assert read_files == [DATA_FILE]


@pytest.mark.parametrize("content", [b"{not json", b'{"format": "dipa-checked", "version": 1, "files": {"'
                                     + DATA_FILE.encode() + b'": {"stat": [1, 2, 3, 4, 5], "rules": "x"}}}'],
                         ids=["not JSON", "an entry of the wrong shape"])
def test_a_malformed_record_of_checked_files_only_means_reading_everything(tmp_path, spec, read_files, content):
    root = tmp_path / "ds"
    with DipaDataset.create(root, spec) as ds:
        ds.append_episodes([make_episode(np.random.default_rng(0))])
    (root / layout.CHECKED).write_bytes(content)
    with DipaDataset.open(root, write=True):
        pass
    assert read_files == [DATA_FILE]


def test_a_folder_in_place_of_the_record_of_checked_files_is_one_line(world):
    root, sentinel = world
    (root / layout.CHECKED).unlink()
    (root / layout.CHECKED).mkdir()
    assert_refused(commands(root)["collect"], root, sentinel, expect="not a regular file")
