"""Hostile input to every command: one line on stderr starting ``error:``, exit status 2, no
traceback, and nothing changed on disk.

Each probe starts from a fresh copy of one workspace (small reach datasets ``ds`` and
``other``, a dataset of another configuration ``odd``, ``ds``'s MCAP export ``rec.mcap``,
a plain LeRobot copy ``plain`` and a ``sentinel`` folder), breaks something in it, runs the
command from inside it and compares every file and folder of the workspace before and after.
``PROBES`` lists every hostile input tried; ``len(PROBES)`` is their number.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.writer import Writer

from dipa_cli.cli import cli
from dipa_cli.convert.mcap_export import export_mcap
from dipa_cli.dataset import DatasetSpec, DipaDataset, Episode
from dipa_cli.tasks.registry import load_task

DATA = "ds/data/chunk-000/file-000.parquet"
EPISODES = "ds/meta/episodes/chunk-000/file-000.parquet"


@dataclass(frozen=True)
class Probe:
    name: str
    args: tuple[str, ...]
    setup: Callable[[Path], None] | None = None
    """Breaks something in the workspace before the command runs."""
    says: str | None = None
    """A fragment the error line must hold."""


PROBES: list[Probe] = []


def probe(name: str, *args, setup=None, says=None) -> None:
    assert name not in {p.name for p in PROBES}, name
    PROBES.append(Probe(name, tuple(str(a) for a in args), setup, says))


# Workspace -------------------------------------------------------------------------------

def reach_episode(rng: np.random.Generator, length: int, seed: int) -> Episode:
    mode = (np.arange(length) >= length - 3).astype(np.int64)
    return Episode(state=rng.normal(size=(length, 5)), action=rng.normal(size=(length, 3)),
                   disturbance=rng.normal(scale=0.1, size=(length, 3)) * (mode == 0)[:, None], mode=mode,
                   iteration=1, seed=seed, success=seed % 2 == 1)


def make_reach_dataset(root: Path, seeds, **options) -> None:
    rng = np.random.default_rng(seeds[0])
    with DipaDataset.create(root, DatasetSpec.from_task(load_task("reach", **options), method="dipa")) as ds:
        ds.append_episodes([reach_episode(rng, 8 + s, s) for s in seeds])


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    ws = tmp_path_factory.mktemp("template")
    make_reach_dataset(ws / "ds", [0, 1, 2])
    make_reach_dataset(ws / "other", [5, 6])
    make_reach_dataset(ws / "odd", [3], max_steps=30)
    export_mcap(ws / "ds", ws / "rec.mcap")
    shutil.copytree(ws / "ds", ws / "plain")
    (ws / "plain/meta/dipa.json").unlink()
    (ws / "sentinel/sub").mkdir(parents=True)
    (ws / "sentinel/notes.txt").write_text("keep me\n")
    (ws / "sentinel/sub/blob.bin").write_bytes(bytes(range(256)))
    return ws


def snapshot(root: Path) -> dict[str, str]:
    """Every file (sha256) and folder under ``root``, the writer lock aside."""
    return {str(p.relative_to(root)): "folder" if p.is_dir() else "special" if not p.is_file()
            else hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.name != ".dipa.lock"}


# Helpers that break things ---------------------------------------------------------------

def edit_json(path: str, change: Callable[[dict], object]) -> Callable[[Path], None]:
    def setup(ws: Path) -> None:
        data = json.loads((ws / path).read_text())
        result = change(data)
        (ws / path).write_text(json.dumps(data if result is None else result))
    return setup


def write(path: str, content: str | bytes) -> Callable[[Path], None]:
    def setup(ws: Path) -> None:
        target = ws / path
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(content if isinstance(content, bytes) else content.encode())
    return setup


def edit_table(path: str, change: Callable[[pa.Table], pa.Table]) -> Callable[[Path], None]:
    def setup(ws: Path) -> None:
        pq.write_table(change(pq.read_table(ws / path)), ws / path)
    return setup


def replace_column(name: str, array: Callable[[pa.Table], pa.Array]) -> Callable[[pa.Table], pa.Table]:
    return lambda t: t.set_column(t.schema.get_field_index(name), name, array(t))


def both(*setups) -> Callable[[Path], None]:
    def setup(ws: Path) -> None:
        for s in setups:
            s(ws)
    return setup


def sidecar(change) -> Callable[[Path], None]:
    return edit_json("ds/meta/dipa.json", change)


def info(change) -> Callable[[Path], None]:
    return edit_json("ds/meta/info.json", change)


def read_recording(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = [(channel.topic, message.log_time, json.loads(message.data))
                    for _, channel, message in reader.iter_messages(log_time_order=True)]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return messages, metadata


def recording(name: str, *, task=None, metadata=None, message=None) -> Callable[[Path], None]:
    """``name``: ``rec.mcap`` rewritten; ``task`` changes the dipa.task metadata record, ``message``
    maps (topic, log time, body) to a new (log time, body) or None to drop it."""
    def setup(ws: Path) -> None:
        messages, meta = read_recording(ws / "rec.mcap")
        if task:
            task(meta["dipa.task"])
        if metadata:
            metadata(meta)
        with open(ws / name, "wb") as f:
            writer = Writer(f)
            writer.start()
            channels = {}
            for topic, time, body in messages:
                if message:
                    changed = message(topic, time, body)
                    if changed is None:
                        continue
                    time, body = changed
                if topic not in channels:
                    schema = writer.register_schema(name=topic, encoding="jsonschema", data=b"{}")
                    channels[topic] = writer.register_channel(topic=topic, message_encoding="json",
                                                              schema_id=schema)
                writer.add_message(channel_id=channels[topic], log_time=time, publish_time=time,
                                   data=json.dumps(body).encode())
            for record, values in meta.items():
                writer.add_metadata(record, values)
            writer.finish()
    return setup


def task_meta(**values) -> Callable[[Path], None]:
    return recording("bad.mcap", task=lambda t: t.update(values))


def on_topic(topic: str, change: Callable[[dict], None], when=lambda body: True):
    def message(t, time, body):
        if t == topic and when(body):
            change(body)
        return time, body
    return message


def first_frame(body) -> bool:
    return body.get("episode_index") == 0 and body.get("frame_index") == 0


EXPORT_MAPPING = {
    "encoding": "json",
    "state": {"topic": "/dipa/state", "field": "values"},
    "action": {"topic": "/dipa/action", "field": "values"},
    "disturbance": {"topic": "/dipa/disturbance", "field": "values"},
    "mode": {"topic": "/dipa/mode", "field": "mode"},
    "success": {"topic": "/dipa/success", "field": "success"},
    "episode": {"topic": "/dipa/state", "field": "episode_index"},
    "task": {"name": "reach"},
}


def mapping(**changes) -> Callable[[Path], None]:
    body = {k: v for k, v in (EXPORT_MAPPING | changes).items() if v is not None}
    return write("map.json", json.dumps(body))


def mode_table(modes, cycle=(0, 1)) -> Callable[[Path], None]:
    return task_meta(modes=json.dumps(modes), cycle=json.dumps(list(cycle)))


REACH_MODES = [{"id": 0, "name": "reach", "manual": True}, {"id": 1, "name": "press", "manual": False}]


# Options ---------------------------------------------------------------------------------

COLLECT = ("collect", "--task", "reach", "--iter", 1, "--episodes", 1)
for name, extra in [
    ("seed -1", ["--seed", -1]),
    ("seed 2**64", ["--seed", 2**64]),
    ("seed abc", ["--seed", "abc"]),
    ("episodes 0", ["--episodes", 0]),
    ("episodes -1", ["--episodes", -1]),
    ("episodes absurd", ["--episodes", 10**12]),
    ("episodes 1.5", ["--episodes", 1.5]),
    ("iter 0", ["--iter", 0]),
    ("iter -2", ["--iter", -2]),
    ("iter 2 of a new dataset", ["--iter", 2]),
    ("iter absurd", ["--iter", 10**9]),
    ("task nope", ["--task", "nope"]),
    ("task empty", ["--task", ""]),
    ("method nope", ["--method", "nope"]),
    ("operator nope", ["--operator", "nope"]),
    ("operator option unknown", ["--operator-option", "nope=1"]),
    ("operator option without =", ["--operator-option", "nope"]),
    ("option without =", ["--option", "max_steps"]),
    ("option empty key", ["--option", "=3"]),
    ("option unknown", ["--option", "nope=1"]),
    ("option partial_automation maybe", ["--option", "partial_automation=maybe"]),
    ("option partial_automation 1", ["--option", "partial_automation=1"]),
    ("option max_steps abc", ["--option", "max_steps=abc"]),
    ("option max_steps 0", ["--option", "max_steps=0"]),
    ("option max_steps -5", ["--option", "max_steps=-5"]),
    ("option max_steps 2.5", ["--option", "max_steps=2.5"]),
    ("option max_steps string", ["--option", 'max_steps="10"']),
    ("option max_steps absurd", ["--option", "max_steps=1000000000000"]),
    ("option max_steps null list", ["--option", "max_steps=[1]"]),
    ("objects 0", ["--objects", 0]),
    ("objects 4", ["--objects", 4]),
    ("objects for reach", ["--objects", 2]),
    ("threshold xx", ["--threshold", "xx"]),
    ("commit-every -1", ["--commit-every", -1]),
    ("commit-every nan", ["--commit-every", "nan"]),
    ("unknown flag", ["--frobnicate"]),
]:
    probe(f"collect {name}", *COLLECT, "--dataset", "new", *extra)

for name, extra in [
    ("objects abc", ["--option", "n_objects=abc"]),
    ("objects true", ["--option", "n_objects=true"]),
    ("objects 7 by option", ["--option", "n_objects=7"]),
    ("threshold 3", ["--option", "threshold=3"]),
]:
    probe(f"collect pick_place {name}", "collect", "--task", "pick_place", "--iter", 1, "--episodes", 1,
          "--dataset", "new", *extra)

probe("collect into a folder that is not a dataset", *COLLECT, "--dataset", "sentinel")
probe("collect into a file", *COLLECT, "--dataset", "sentinel/notes.txt")
probe("collect below a file", *COLLECT, "--dataset", "sentinel/notes.txt/new")
probe("collect into a dataset of another method", *COLLECT, "--dataset", "ds", "--method", "bc")
probe("collect into a dataset of another configuration", *COLLECT, "--dataset", "ds", "--option", "max_steps=30")
probe("collect skipping an iteration", *COLLECT[:3], "--iter", 3, "--episodes", 1, "--dataset", "ds")
probe("collect without its Σ", *COLLECT[:3], "--iter", 2, "--episodes", 1, "--dataset", "ds", says="Σ_2")
probe("collect into a dataset with a garbage sidecar", *COLLECT, "--dataset", "ds",
      setup=write("ds/meta/dipa.json", "{not json"))
probe("collect into a dataset with an odd Σ", *COLLECT, "--dataset", "ds",
      setup=sidecar(lambda m: m["sigma_history"][0].update(sigma=[0.0])))
probe("collect into a dataset with garbage stats", *COLLECT, "--dataset", "ds", setup=write("ds/meta/stats.json", "{"))
probe("collect into the default folder, iter 2", "collect", "--task", "reach", "--iter", 2, "--episodes", 1)

RUN = ("run", "--task", "reach", "--methods", "bc", "--iterations", 1, "--episodes", 1, "--runs", 1,
       "--test-episodes", 1, "--epochs", 1, "--workers", 1)
for name, extra in [
    ("task nope", ["--task", "nope"]),
    ("methods nope", ["--methods", "nope"]),
    ("methods empty", ["--methods", ""]),
    ("methods commas", ["--methods", ",,"]),
    ("methods bad mask", ["--methods", "dipa:nope"]),
    ("methods mask for bc", ["--methods", "bc:union"]),
    ("iterations 0", ["--iterations", 0]),
    ("iterations -1", ["--iterations", -1]),
    ("iterations absurd", ["--iterations", 10**9]),
    ("episodes 0", ["--episodes", 0]),
    ("episodes absurd", ["--episodes", 10**12]),
    ("runs 0", ["--runs", 0]),
    ("runs -3", ["--runs", -3]),
    ("runs absurd", ["--runs", 10**9]),
    ("first-seed -1", ["--first-seed", -1]),
    ("test-episodes 0", ["--test-episodes", 0]),
    ("test-episodes absurd", ["--test-episodes", 10**12]),
    ("epochs 0", ["--epochs", 0]),
    ("epochs -5", ["--epochs", -5]),
    ("epochs absurd", ["--epochs", 10**12]),
    ("patience -1", ["--patience", -1]),
    ("stall-steps -1", ["--stall-steps", -1]),
    ("workers 0", ["--workers", 0]),
    ("workers -1", ["--workers", -1]),
    ("workers absurd", ["--workers", 10**6]),
    ("decoding nope", ["--decoding", "nope"]),
    ("decoding empty", ["--decoding", ""]),
    ("objects abc", ["--objects", "a,b"]),
    ("objects 4 for pick_place", ["--task", "pick_place", "--objects", "4"]),
    ("threshold zz for pick_place", ["--task", "pick_place", "--threshold", "zz"]),
    ("option unknown", ["--option", "nope=1,2"]),
    ("option without =", ["--option", "max_steps"]),
    ("option max_steps abc", ["--option", "max_steps=abc"]),
    ("option partial_automation against bc", ["--option", "partial_automation=true"]),
]:
    probe(f"run {name}", *RUN, "--out", "study", *extra)
probe("run names --runs, not the seeds it counts", *RUN, "--out", "study", "--runs", 0, says="'--runs'")
probe("run into a folder that is not an experiment", *RUN, "--out", "sentinel")
probe("run into a dataset", *RUN, "--out", "ds")
probe("run into a file", *RUN, "--out", "sentinel/notes.txt")
probe("run with a garbage experiment.json", *RUN, "--out", "study",
      setup=write("study/experiment.json", "{garbage"))
probe("run with an experiment.json of the wrong shape", *RUN, "--out", "study",
      setup=write("study/experiment.json", "[1, 2]"))

TRAIN = ("train", "--dataset", "ds", "--iter", 1, "--seeds", 1, "--epochs", 1)
for name, extra in [
    ("seeds 0", ["--seeds", 0]),
    ("seeds -1", ["--seeds", -1]),
    ("seeds absurd", ["--seeds", 10**9]),
    ("first-seed -1", ["--first-seed", -1]),
    ("epochs 0", ["--epochs", 0]),
    ("epochs absurd", ["--epochs", 10**12]),
    ("patience -1", ["--patience", -1]),
    ("batch-size 0", ["--batch-size", 0]),
    ("batch-size absurd", ["--batch-size", 10**12]),
    ("lr 0", ["--lr", 0]),
    ("lr -1", ["--lr", -1]),
    ("lr nan", ["--lr", "nan"]),
    ("lr inf", ["--lr", "inf"]),
    ("val-fraction 1.5", ["--val-fraction", 1.5]),
    ("val-fraction -0.1", ["--val-fraction", -0.1]),
    ("val-fraction nan", ["--val-fraction", "nan"]),
    ("hidden abc", ["--hidden", "abc"]),
    ("hidden 0", ["--hidden", "0"]),
    ("hidden negative", ["--hidden", "64,-1"]),
    ("hidden empty", ["--hidden", ""]),
    ("hidden absurd width", ["--hidden", str(10**9)]),
    ("hidden absurd depth", ["--hidden", ",".join(["8"] * 1000)]),
    ("iter 0", ["--iter", 0]),
    ("iter 5 beyond the data", ["--iter", 5]),
    ("device tpu", ["--device", "tpu"]),
    ("dataset missing", ["--dataset", "missing"]),
    ("dataset not a dataset", ["--dataset", "sentinel"]),
]:
    probe(f"train {name}", *TRAIN, *extra)

EVALUATE = ("evaluate", "--dataset", "ds", "--iter", 1, "--test-episodes", 1, "--workers", 1)
for name, extra in [
    ("test-episodes 0", ["--test-episodes", 0]),
    ("test-episodes absurd", ["--test-episodes", 10**12]),
    ("workers 0", ["--workers", 0]),
    ("workers absurd", ["--workers", 10**6]),
    ("seed -1", ["--seed", -1]),
    ("stall-steps -1", ["--stall-steps", -1]),
    ("iter 0", ["--iter", 0]),
    ("without policies", []),
    ("option unknown", ["--option", "nope=1"]),
    ("decoding nope", ["--decoding", "nope"]),
    ("dataset not a dataset", ["--dataset", "sentinel"]),
]:
    probe(f"evaluate {name}", *EVALUATE, *extra)

UPDATE = ("update-disturbance", "--dataset", "ds", "--iter", 1)
for name, extra in [
    ("iter 0", ["--iter", 0]),
    ("without policies", []),
    ("folds 1", ["--held-out", "--folds", 1]),
    ("folds 0", ["--held-out", "--folds", 0]),
    ("folds absurd", ["--held-out", "--folds", 10**9]),
    ("mask nope", ["--mask", "nope"]),
    ("decoding nope", ["--decoding", "nope"]),
]:
    probe(f"update-disturbance {name}", *UPDATE, *extra)

probe("report of a missing folder", "report", "--experiment", "missing")
probe("report of a folder that is not an experiment", "report", "--experiment", "sentinel")
probe("report of neither an experiment nor a dataset", "report", says="one of --experiment and --dataset")
probe("report of an experiment and a dataset at once", "report", "--experiment", "sentinel", "--dataset", "ds",
      says="one of --experiment and --dataset")
probe("unknown command", "frobnicate")
probe("dataset unknown subcommand", "dataset", "frobnicate")


# MCAP import -----------------------------------------------------------------------------

IMPORT_NEW = ("import-mcap", "bad.mcap", "--dataset", "new", "--iter", 1)
for name, values in [
    ("fps 0", {"fps": "0"}), ("fps -10", {"fps": "-10"}), ("fps nan", {"fps": "nan"}),
    ("fps 1e7", {"fps": "1e7"}), ("fps 10000000", {"fps": "10000000"}), ("fps abc", {"fps": "abc"}),
    ("fps empty", {"fps": ""}), ("fps 10.5", {"fps": "10.5"}), ("fps inf", {"fps": "inf"}),
    ("config not an object", {"config": "[]"}), ("config not JSON", {"config": "{"}),
    ("config with an unknown option", {"config": json.dumps({"nope": 1, "partial_automation": True})}),
    ("config with a bad max_steps", {"config": json.dumps({"max_steps": -1, "partial_automation": True})}),
    ("config against the mode table", {"config": json.dumps({"partial_automation": False})}),
    ("method nope", {"method": json.dumps("nope")}), ("method a number", {"method": "5"}),
    ("name empty", {"name": ""}),
    ("state names empty", {"state_names": "[]"}), ("state names not a list", {"state_names": '"abc"'}),
    ("state names numbers", {"state_names": "[1, 2, 3, 4, 5]"}),
    ("state names absurd", {"state_names": json.dumps([f"s{i}" for i in range(100_000)])}),
    ("action names too few", {"action_names": '["dx"]'}),
    ("modes not JSON", {"modes": "abc"}), ("modes a number", {"modes": "5"}), ("modes numbers", {"modes": "[1, 2]"}),
    ("modes empty", {"modes": "[]"}),
    ("modes id a string", {"modes": json.dumps([{"id": "x", "name": "reach", "manual": True}])}),
    ("modes manual a string", {"modes": json.dumps([dict(REACH_MODES[0], manual="yes"), REACH_MODES[1]])}),
    ("cycle empty", {"cycle": "[]"}), ("cycle a string", {"cycle": '"0"'}),
]:
    probe(f"import-mcap metadata {name}", *IMPORT_NEW, setup=task_meta(**values))
probe("import-mcap metadata fps missing", *IMPORT_NEW, setup=recording("bad.mcap", task=lambda t: t.pop("fps")))
probe("import-mcap metadata not written by dipa", *IMPORT_NEW,
      setup=recording("bad.mcap", metadata=lambda m: m.pop("dipa.task")))
for name, modes, cycle in [
    ("duplicate ids", [REACH_MODES[0], dict(REACH_MODES[1], id=0)], [0]),
    ("ids not from 0", [dict(REACH_MODES[0], id=1), dict(REACH_MODES[1], id=2)], [1, 2]),
    ("cycle names a missing mode", REACH_MODES, [0, 5]),
    ("cycle repeats a mode", REACH_MODES, [0, 1, 0]),
    ("no manual mode", [dict(REACH_MODES[0], manual=False), REACH_MODES[1]], [0, 1]),
    ("absurd mode count", [{"id": i, "name": f"m{i}", "manual": True} for i in range(5000)], [0, 1]),
]:
    probe(f"import-mcap mode table {name}", *IMPORT_NEW, setup=mode_table(modes, cycle))


def set_values(value):
    return lambda body: body.update(values=value)


for name, topic, change, when in [
    ("state NaN", "/dipa/state", set_values([float("nan")] * 5), first_frame),
    ("state infinite", "/dipa/state", set_values([float("inf")] * 5), first_frame),
    ("state too narrow", "/dipa/state", set_values([1.0, 2.0]), lambda b: True),
    ("state ragged", "/dipa/state", set_values([1.0, 2.0]), first_frame),
    ("state strings", "/dipa/state", set_values(["a"] * 5), first_frame),
    ("state null", "/dipa/state", set_values(None), first_frame),
    ("state a dict", "/dipa/state", set_values({"x": 1}), first_frame),
    ("state empty", "/dipa/state", set_values([]), lambda b: True),
    ("action NaN", "/dipa/action", set_values([float("nan")] * 3), first_frame),
    ("action too wide", "/dipa/action", set_values([0.0] * 4), lambda b: True),
    ("disturbance NaN", "/dipa/disturbance", set_values([float("nan")] * 3), first_frame),
    ("disturbance too narrow", "/dipa/disturbance", set_values([0.0]), lambda b: True),
    ("mode 7", "/dipa/mode", lambda b: b.update(mode=7), first_frame),
    ("mode -1", "/dipa/mode", lambda b: b.update(mode=-1), first_frame),
    ("mode 0.5", "/dipa/mode", lambda b: b.update(mode=0.5), first_frame),
    ("mode NaN", "/dipa/mode", lambda b: b.update(mode=float("nan")), first_frame),
    ("mode a string", "/dipa/mode", lambda b: b.update(mode="reach"), first_frame),
    ("mode null", "/dipa/mode", lambda b: b.update(mode=None), first_frame),
    ("mode a list", "/dipa/mode", lambda b: b.update(mode=[0, 1]), first_frame),
    ("episode index a list", "/dipa/state", lambda b: b.update(episode_index=[b["episode_index"]]), lambda b: True),
    ("episode index a dict", "/dipa/state", lambda b: b.update(episode_index={"e": 1}), first_frame),
    ("success a string", "/dipa/success", lambda b: b.update(success="yes"), lambda b: True),
]:
    probe(f"import-mcap message {name}", *IMPORT_NEW,
          setup=recording("bad.mcap", message=on_topic(topic, change, when)))


def late(seconds: float):
    """The last frame of the recording ``seconds`` after the others, on every topic."""
    def message(topic, time, body):
        if body["episode_index"] == 2 and body["frame_index"] == 9:
            return time + int(seconds * 1e9), body
        return time, body
    return message


probe("import-mcap an episode spanning a year", *IMPORT_NEW,
      setup=recording("bad.mcap", message=late(365 * 86400)), says="frames")
probe("import-mcap an episode spanning centuries", *IMPORT_NEW,
      setup=recording("bad.mcap", message=late(9e9)), says="frames")
probe("import-mcap fps 1000 over a day", *IMPORT_NEW,
      setup=recording("bad.mcap", task=lambda t: t.update(fps="1000", name="teleop"), message=late(86400)),
      says="frames")
probe("import-mcap no state messages", *IMPORT_NEW,
      setup=recording("bad.mcap", message=lambda t, time, b: None if t == "/dipa/state" else (time, b)))
probe("import-mcap no messages at all", *IMPORT_NEW, setup=recording("bad.mcap", message=lambda t, time, b: None))

for name, content in [
    ("empty file", b""),
    ("garbage bytes", bytes(range(256)) * 4),
    ("only the magic", b"\x89MCAP0\r\n"),
    ("text", b"hello, world\n"),
]:
    probe(f"import-mcap recording {name}", *IMPORT_NEW, setup=write("bad.mcap", content))


def cut(size: Callable[[int], int]) -> Callable[[Path], None]:
    def setup(ws: Path) -> None:
        data = (ws / "rec.mcap").read_bytes()
        (ws / "bad.mcap").write_bytes(data[:size(len(data))])
    return setup


def chunk_claiming(size: int) -> Callable[[Path], None]:
    """``rec.mcap`` with its first chunk, and the summary's index of it, claiming to unpack to ``size`` bytes."""
    def setup(ws: Path) -> None:
        data = bytearray((ws / "rec.mcap").read_bytes())
        with open(ws / "rec.mcap", "rb") as f:
            index = make_reader(f).get_summary().chunk_indexes[0]

        def encoded(record) -> bytes:
            builder = RecordBuilder()
            record.write(builder)
            return builder.end()

        old, new = encoded(index), encoded(dataclasses.replace(index, uncompressed_size=size))
        assert data.count(old) == 1
        data = data.replace(old, new)
        at = index.chunk_start_offset + 9 + 16  # opcode and length, start and end times
        data[at:at + 8] = struct.pack("<Q", size)
        (ws / "bad.mcap").write_bytes(bytes(data))
    return setup


probe("import-mcap a chunk claiming 2**62 bytes", *IMPORT_NEW, setup=chunk_claiming(2**62), says="unpacks to")
probe("import-mcap recording truncated by half", *IMPORT_NEW, setup=cut(lambda n: n // 2))
probe("import-mcap recording truncated to its header", *IMPORT_NEW, setup=cut(lambda n: 40))
probe("import-mcap recording without its last byte", *IMPORT_NEW, setup=cut(lambda n: n - 1))
probe("import-mcap recording with junk appended", *IMPORT_NEW,
      setup=lambda ws: (ws / "bad.mcap").write_bytes((ws / "rec.mcap").read_bytes() + b"junk" * 10))
probe("import-mcap recording missing", "import-mcap", "missing.mcap", "--dataset", "new", "--iter", 1)
probe("import-mcap recording a folder", "import-mcap", "sentinel", "--dataset", "new", "--iter", 1)
probe("import-mcap iter 0", "import-mcap", "rec.mcap", "--dataset", "new", "--iter", 0)
probe("import-mcap iter 2 of a new dataset", "import-mcap", "rec.mcap", "--dataset", "new", "--iter", 2)
probe("import-mcap into a folder that is not a dataset", "import-mcap", "rec.mcap", "--dataset", "sentinel",
      "--iter", 1)
probe("import-mcap into a file", "import-mcap", "rec.mcap", "--dataset", "sentinel/notes.txt", "--iter", 1)
probe("import-mcap into a dataset's folder", "import-mcap", "rec.mcap", "--dataset", "ds/data", "--iter", 1)
probe("import-mcap into a dataset of another configuration", "import-mcap", "rec.mcap", "--dataset", "odd",
      "--iter", 1)
probe("import-mcap into a dataset with an odd Σ", "import-mcap", "rec.mcap", "--dataset", "ds", "--iter", 1,
      setup=sidecar(lambda m: m["sigma_history"][0].update(sigma=[0.0])))

IMPORT_MAPPED = ("import-mcap", "rec.mcap", "--dataset", "ds", "--iter", 1, "--map", "map.json")
for name, content in [
    ("not JSON", "{encoding: json"),
    ("TOML", 'encoding = "json"\n[state]\ntopic = "/dipa/state"\nfield = "values"\n'),
    ("binary", b"\xff\xfe\x00garbage"),
    ("empty", ""),
    ("a list", "[]"),
    ("null", "null"),
    ("a string", '"json"'),
    ("NaN", "NaN"),
    ("deeply nested", "[" * 100_000 + "]" * 100_000),
]:
    probe(f"import-mcap mapping {name}", *IMPORT_MAPPED, setup=write("map.json", content))
probe("import-mcap mapping missing", "import-mcap", "rec.mcap", "--dataset", "ds", "--iter", 1, "--map", "nope.json")
probe("import-mcap mapping a folder", "import-mcap", "rec.mcap", "--dataset", "ds", "--iter", 1, "--map", "sentinel")
for name, changes in [
    ("encoding missing", {"encoding": None}),
    ("encoding protobuf", {"encoding": "protobuf"}),
    ("encoding a list", {"encoding": ["json"]}),
    ("state missing", {"state": None}),
    ("state a string", {"state": "/dipa/state"}),
    ("state topic a number", {"state": {"topic": 5, "field": "values"}}),
    ("state topic missing", {"state": {"topic": "/robot/joints", "field": "values"}}),
    ("state field a number", {"state": {"topic": "/dipa/state", "field": 5}}),
    ("state field missing", {"state": {"topic": "/dipa/state", "field": "position"}}),
    ("state field too deep", {"state": {"topic": "/dipa/state", "field": "values.0.x"}}),
    ("state field index out of range", {"state": {"topic": "/dipa/state", "field": "values.99"}}),
    ("state fields empty", {"state": {"topic": "/dipa/state", "fields": []}}),
    ("state fields empty string", {"state": {"topic": "/dipa/state", "fields": [""]}}),
    ("state field and fields", {"state": {"topic": "/dipa/state", "field": "values", "fields": ["values"]}}),
    ("state interpolation cubic", {"state": {"topic": "/dipa/state", "field": "values", "interpolation": "cubic"}}),
    ("state unknown key", {"state": {"topic": "/dipa/state", "field": "values", "scale": 2}}),
    ("state a string field", {"state": {"topic": "/dipa/mode", "fields": ["name"] * 5}}),
    ("action too narrow", {"action": {"topic": "/dipa/action", "fields": ["values.0", "values.1"]}}),
    ("mode as toggles", {"mode": {"topic": "/dipa/mode", "field": "mode", "as": "toggles"}}),
    ("mode a list field", {"mode": {"topic": "/dipa/state", "field": "values"}}),
    ("mode names", {"mode": {"topic": "/dipa/mode", "field": "name"}}),
    ("mode interpolation", {"mode": {"topic": "/dipa/mode", "field": "mode", "interpolation": "linear"}}),
    ("disturbance too narrow", {"disturbance": {"topic": "/dipa/disturbance", "fields": ["values.0"]}}),
    ("success a name", {"success": {"topic": "/dipa/mode", "field": "name"}}),
    ("episode a list", {"episode": {"topic": "/dipa/state", "field": "values"}}),
    ("unknown key", {"camera": {"topic": "/cam"}}),
    ("task a string", {"task": "reach"}),
    ("task name a number", {"task": {"name": 5}}),
    ("task name nope", {"task": {"name": "nope"}}),
    ("task config a list", {"task": {"name": "reach", "config": []}}),
    ("task config unknown option", {"task": {"name": "reach", "config": {"nope": 1}}}),
    ("task config bad max_steps", {"task": {"name": "reach", "config": {"max_steps": -1}}}),
    ("task config partial_automation maybe", {"task": {"name": "reach", "config": {"partial_automation": "maybe"}}}),
    ("task method nope", {"task": {"name": "reach", "method": "nope"}}),
    ("task method a number", {"task": {"name": "reach", "method": 5}}),
    ("task unknown key", {"task": {"name": "reach", "robot": "ur5e"}}),
    ("operator kind not a plain name", {"operator": {"kind": "Robot arm!"}}),
    ("operator id a number", {"operator": {"id": 5}}),
    ("operator a string", {"operator": "alice"}),
]:
    probe(f"import-mcap mapping {name}", *IMPORT_MAPPED, setup=mapping(**changes))
probe("import-mcap mapping task nope into a new dataset", "import-mcap", "rec.mcap", "--dataset", "new", "--iter", 1,
      "--map", "map.json", setup=mapping(task={"name": "nope"}))
probe("import-mcap mapping a pick_place task into a new dataset", "import-mcap", "rec.mcap", "--dataset", "new",
      "--iter", 1, "--map", "map.json", setup=mapping(task={"name": "pick_place"}))


# validate --------------------------------------------------------------------------------

VALIDATE = ("dataset", "validate", "--dataset", "ds")


def data_file(change) -> Callable[[Path], None]:
    return edit_table(DATA, change)


def ragged_state(t: pa.Table) -> pa.Array:
    rows = t.column("observation.state").to_pylist()
    rows[0] = rows[0][:2]
    return pa.array(rows, pa.list_(pa.float32()))


MODES_OUTSIDE = data_file(replace_column("mode", lambda t: pa.array(np.full(t.num_rows, 9, np.int64))))
SECOND_DATA_FILE = lambda ws: shutil.copy(ws / DATA, ws / "ds/data/chunk-000/file-001.parquet")  # noqa: E731
for name, setup in [
    ("Σ too short", sidecar(lambda m: m["sigma_history"][0].update(sigma=[0.0]))),
    ("Σ too long", sidecar(lambda m: m["sigma_history"][0].update(sigma=[0.0] * 4))),
    ("Σ negative", sidecar(lambda m: m["sigma_history"][0].update(sigma=[-1.0, 0.0, 0.0]))),
    ("Σ NaN", lambda ws: (ws / "ds/meta/dipa.json").write_text(
        (ws / "ds/meta/dipa.json").read_text().replace('"sigma": [0.0, 0.0, 0.0]', '"sigma": [NaN, 0.0, 0.0]'))),
    ("Σ a vector marked full", sidecar(lambda m: m["sigma_history"][0].update(full_covariance=True))),
    ("Σ a matrix of the wrong size", sidecar(lambda m: m["sigma_history"][0].update(
        sigma=[[0.0, 0.0], [0.0, 0.0]], full_covariance=True))),
    ("Σ a ragged matrix", sidecar(lambda m: m["sigma_history"][0].update(
        sigma=[[0.0], [0.0, 0.0, 0.0], [0.0]], full_covariance=True))),
    ("Σ a matrix not marked full", sidecar(lambda m: m["sigma_history"][0].update(sigma=[[0.0] * 3] * 3))),
    ("Σ history starting at 2", sidecar(lambda m: m["sigma_history"][0].update(iteration=2))),
    ("task config with an unknown option", sidecar(lambda m: m["task"]["config"].update(nope=1))),
    ("task config with a bad max_steps", sidecar(lambda m: m["task"]["config"].update(max_steps=-1))),
    ("task config with an absurd max_steps", sidecar(lambda m: m["task"]["config"].update(max_steps=10**15))),
    ("task config against the mode table", sidecar(lambda m: m["task"]["config"].update(partial_automation=False))),
    ("method nope", sidecar(lambda m: m.update(method="nope"))),
    ("state names against the task", both(sidecar(lambda m: m["state_names"].reverse()),
                                         info(lambda i: i["features"]["observation.state"]["names"].reverse()))),
    ("mode ids repeated", sidecar(lambda m: m["modes"][1].update(id=0))),
    ("cycle names a missing mode", sidecar(lambda m: m.update(cycle=[0, 5]))),
    ("cycle repeats a mode", sidecar(lambda m: m.update(cycle=[0, 1, 0]))),
    ("no manual mode", sidecar(lambda m: m["modes"][0].update(manual=False))),
    ("sidecar episode length", sidecar(lambda m: m["episodes"][0].update(length=99))),
    ("sidecar episode repeated", sidecar(lambda m: m["episodes"].append(m["episodes"][0]))),
    ("sidecar a list", write("ds/meta/dipa.json", "[]")),
    ("sidecar not JSON", write("ds/meta/dipa.json", "{")),
    ("sidecar binary", write("ds/meta/dipa.json", b"\xff\xfe")),
    ("feature shape wrong", info(lambda i: i["features"]["observation.state"].update(shape=[4]))),
    ("feature shape a number", info(lambda i: i["features"]["observation.state"].update(shape=5))),
    ("feature shape a string", info(lambda i: i["features"]["action"].update(shape="abc"))),
    ("feature dtype float64", info(lambda i: i["features"]["action"].update(dtype="float64"))),
    ("feature dtype missing", info(lambda i: i["features"]["mode"].pop("dtype"))),
    ("feature a string", info(lambda i: i["features"].update({"observation.state": "x"}))),
    ("feature names differ", info(lambda i: i["features"]["action"].update(names=["a", "b", "c"]))),
    ("timestamp feature missing", info(lambda i: i["features"].pop("timestamp"))),
    ("features a list", info(lambda i: i.update(features=["mode", "iteration", "disturbance"]))),
    ("features a number", info(lambda i: i.update(features=5))),
    ("fps missing", info(lambda i: i.pop("fps"))),
    ("fps a string", info(lambda i: i.update(fps="abc"))),
    ("fps 0", info(lambda i: i.update(fps=0))),
    ("fps -10", info(lambda i: i.update(fps=-10))),
    ("fps 10.5", info(lambda i: i.update(fps=10.5))),
    ("fps absurd", info(lambda i: i.update(fps=10**7))),
    ("fps true", info(lambda i: i.update(fps=True))),
    ("total_episodes missing", info(lambda i: i.pop("total_episodes"))),
    ("total_frames a string", info(lambda i: i.update(total_frames="x"))),
    ("total_episodes wrong", info(lambda i: i.update(total_episodes=7))),
    ("info.json a list", write("ds/meta/info.json", "[]")),
    ("stats.json garbage", write("ds/meta/stats.json", "{garbage")),
    ("stats.json a list", write("ds/meta/stats.json", "[]")),
    ("stats.json empty object", write("ds/meta/stats.json", "{}")),
    ("stats.json binary", write("ds/meta/stats.json", b"\xff\x00")),
    ("stats.json feature missing", edit_json("ds/meta/stats.json", lambda s: s.pop("action"))),
    ("stats.json mean of the wrong width", edit_json("ds/meta/stats.json", lambda s: s["action"].update(mean=[0.0]))),
    ("stats.json mean a string", edit_json("ds/meta/stats.json", lambda s: s["action"].update(mean="x"))),
    ("stats.json count missing", edit_json("ds/meta/stats.json", lambda s: s["action"].pop("count"))),
    ("tasks.parquet garbage", write("ds/meta/tasks.parquet", b"PAR1garbagePAR1")),
    ("tasks.parquet empty", edit_table("ds/meta/tasks.parquet", lambda t: t.slice(0, 0))),
    ("tasks.parquet without task", edit_table("ds/meta/tasks.parquet", lambda t: t.drop(["task"]))),
    ("tasks.parquet task a number", edit_table("ds/meta/tasks.parquet", replace_column(
        "task", lambda t: pa.array([5], pa.int64())))),
    ("tasks.parquet task_index 3", edit_table("ds/meta/tasks.parquet", replace_column(
        "task_index", lambda t: pa.array([3], pa.int64())))),
    ("data truncated", lambda ws: (ws / DATA).write_bytes((ws / DATA).read_bytes()[:300])),
    ("data without rows", data_file(lambda t: t.slice(0, 0))),
    ("data state ragged", data_file(replace_column("observation.state", ragged_state))),
    ("data mode float", data_file(replace_column("mode", lambda t: pa.array(
        t.column("mode").to_numpy().astype(np.float64))))),
    ("data mode 9", MODES_OUTSIDE),
    ("data episode index negative", data_file(replace_column("episode_index", lambda t: pa.array(
        t.column("episode_index").to_numpy() - 5)))),
    ("data without a column", data_file(lambda t: t.drop(["iteration"]))),
    ("data a second file", SECOND_DATA_FILE),
    ("episodes truncated", lambda ws: (ws / EPISODES).write_bytes((ws / EPISODES).read_bytes()[:100])),
    ("episodes without episode_index", edit_table(EPISODES, lambda t: t.drop(["episode_index"]))),
    ("episodes without dataset_from_index", edit_table(EPISODES, lambda t: t.drop(["dataset_from_index"]))),
    ("episodes index a string", edit_table(EPISODES, replace_column(
        "episode_index", lambda t: pa.array([str(i) for i in range(t.num_rows)])))),
    ("episodes without rows", edit_table(EPISODES, lambda t: t.slice(0, 0))),
]:
    probe(f"validate {name}", *VALIDATE, setup=setup)


# Other readers of a damaged dataset: info, verify, train, evaluate -----------------------------

for name, setup in [
    ("features a number", info(lambda i: i.update(features=5))),
    ("fps a string", info(lambda i: i.update(fps="abc"))),
    ("total_frames a string", info(lambda i: i.update(total_frames="x"))),
    ("fps missing", info(lambda i: i.pop("fps"))),
    ("total_episodes missing", info(lambda i: i.pop("total_episodes"))),
    ("info.json binary", write("ds/meta/info.json", b"\xff\xfe")),
    ("sidecar binary", write("ds/meta/dipa.json", b"\xff\xfe")),
]:
    probe(f"info with {name}", "dataset", "info", "--dataset", "ds", setup=setup)
for name, content in [
    ("garbage", "{garbage"), ("a list", "[]"), ("binary", b"\xff\xfe"),
    ("entries of the wrong type", '{"format": "dipa-manifest", "files": {"meta/info.json": 5}}'),
]:
    probe(f"verify with a manifest that is {name}", "dataset", "verify", "--dataset", "ds",
          setup=write("ds/meta/manifest.json", content))
probe("train on a dataset with truncated data", *TRAIN,
      setup=lambda ws: (ws / DATA).write_bytes((ws / DATA).read_bytes()[:300]))
probe("train on a dataset with fps a string", *TRAIN, setup=info(lambda i: i.update(fps="abc")))
probe("train on a dataset with modes outside the table", *TRAIN, setup=MODES_OUTSIDE)
probe("evaluate with a name leaving the dataset", *EVALUATE, "--name", "../../escape")
probe("evaluate with an absolute name", *EVALUATE, "--name", "/tmp/escape")


# merge, export, compact, import-lerobot ----------------------------------------------------

MERGE = ("dataset", "merge", "ds", "other", "--out", "merged")
probe("merge a dataset with itself", "dataset", "merge", "ds", "ds", "--out", "merged")
probe("merge a dataset with its own path spelled otherwise", "dataset", "merge", "ds", "./ds/", "--out", "merged")
probe("merge a missing dataset", "dataset", "merge", "ds", "missing", "--out", "merged")
probe("merge a folder that is not a dataset", "dataset", "merge", "ds", "sentinel", "--out", "merged")
probe("merge another configuration", "dataset", "merge", "ds", "odd", "--out", "merged")
probe("merge into a folder that is not empty", "dataset", "merge", "ds", "other", "--out", "sentinel")
probe("merge into a file", "dataset", "merge", "ds", "other", "--out", "sentinel/notes.txt")
probe("merge into a source", "dataset", "merge", "ds", "other", "--out", "ds/merged")
probe("merge into the other source", "dataset", "merge", "ds", "other", "--out", "other/meta/merged")
for name, setup in [
    ("Σ too short", sidecar(lambda m: m["sigma_history"][0].update(sigma=[0.0]))),
    ("truncated data", lambda ws: (ws / DATA).write_bytes((ws / DATA).read_bytes()[:300])),
    ("modes outside the table", MODES_OUTSIDE),
    ("NaN state", data_file(replace_column("observation.state", lambda t: pa.array(
        [[float("nan")] * 5] * t.num_rows, pa.list_(pa.float32(), 5))))),
    ("garbage stats", write("ds/meta/stats.json", "{garbage")),
    ("garbage tasks", write("ds/meta/tasks.parquet", b"PAR1garbagePAR1")),
    ("an unknown task option", sidecar(lambda m: m["task"]["config"].update(nope=1))),
    ("no rows in data", data_file(lambda t: t.slice(0, 0))),
    ("episodes without rows", edit_table(EPISODES, lambda t: t.slice(0, 0))),
    ("fps a string", info(lambda i: i.update(fps="abc"))),
]:
    probe(f"merge a source with {name}", *MERGE, setup=setup)

EXPORT = ("export-mcap", "--dataset", "ds", "--out", "out.mcap")
for name, spec in [("abc", "abc"), ("reversed range", "5-2"), ("out of range", "99"), ("negative", "-1"),
                   ("absurd range", "0-99999999999999"), ("empty", ""), ("double comma", "1,,2"), ("dash", "-"),
                   ("huge index", str(2**70))]:
    probe(f"export-mcap episode-ids {name}", *EXPORT, "--episode-ids", spec)
probe("export-mcap a missing dataset", "export-mcap", "--dataset", "missing", "--out", "out.mcap")
probe("export-mcap a folder that is not a dataset", "export-mcap", "--dataset", "sentinel", "--out", "out.mcap")
probe("export-mcap onto a folder", "export-mcap", "--dataset", "ds", "--out", "sentinel")
probe("export-mcap below a file", "export-mcap", "--dataset", "ds", "--out", "sentinel/notes.txt/out.mcap")
probe("export-mcap into the dataset", "export-mcap", "--dataset", "ds", "--out", "ds/meta/out.mcap")
probe("export-mcap into a new folder from a missing dataset", "export-mcap", "--dataset", "missing",
      "--out", "new/dir/out.mcap")
for name, setup in [
    ("truncated data", lambda ws: (ws / DATA).write_bytes((ws / DATA).read_bytes()[:300])),
    ("modes outside the table", MODES_OUTSIDE),
    ("Σ too short", sidecar(lambda m: m["sigma_history"][0].update(sigma=[0.0]))),
    ("a ragged state", data_file(replace_column("observation.state", ragged_state))),
    ("no rows in data", data_file(lambda t: t.slice(0, 0))),
    ("garbage tasks", write("ds/meta/tasks.parquet", b"PAR1garbagePAR1")),
]:
    probe(f"export-mcap a dataset with {name}", "export-mcap", "--dataset", "ds", "--out", "new/out.mcap", setup=setup)

for name, setup in [
    ("truncated data", lambda ws: (ws / DATA).write_bytes((ws / DATA).read_bytes()[:300])),
    ("modes outside the table", MODES_OUTSIDE),
    ("a second data file without episodes", SECOND_DATA_FILE),
    ("garbage stats", write("ds/meta/stats.json", "{garbage")),
]:
    probe(f"compact a dataset with {name}", "dataset", "compact", "--dataset", "ds", setup=setup)

LEROBOT = ("dataset", "import-lerobot", "plain", "--out", "new", "--mode", "0=reach:manual", "--mode", "1=press:auto")
PLAIN_INFO = "plain/meta/info.json"
PLAIN_DATA = "plain/data/chunk-000/file-000.parquet"
for name, setup in [
    ("info.json garbage", write(PLAIN_INFO, "{garbage")),
    ("info.json binary", write(PLAIN_INFO, b"\xff\xfe")),
    ("info.json a list", write(PLAIN_INFO, "[]")),
    ("fps a string", edit_json(PLAIN_INFO, lambda i: i.update(fps="abc"))),
    ("fps 0", edit_json(PLAIN_INFO, lambda i: i.update(fps=0))),
    ("fps -5", edit_json(PLAIN_INFO, lambda i: i.update(fps=-5))),
    ("fps absurd", edit_json(PLAIN_INFO, lambda i: i.update(fps=10**7))),
    ("fps 10.5", edit_json(PLAIN_INFO, lambda i: i.update(fps=10.5))),
    ("fps missing", edit_json(PLAIN_INFO, lambda i: i.pop("fps"))),
    ("features a list", edit_json(PLAIN_INFO, lambda i: i.update(features=[]))),
    ("state missing", edit_json(PLAIN_INFO, lambda i: i["features"].pop("observation.state"))),
    ("state a string", edit_json(PLAIN_INFO, lambda i: i["features"].update({"observation.state": "x"}))),
    ("state shape [0]", edit_json(PLAIN_INFO, lambda i: i["features"]["observation.state"].update(shape=[0]))),
    ("state shape absurd", edit_json(PLAIN_INFO, lambda i: i["features"]["observation.state"].update(
        shape=[10**9], names=None))),
    ("state shape a string", edit_json(PLAIN_INFO, lambda i: i["features"]["observation.state"].update(shape="ab"))),
    ("state shape [5, 2]", edit_json(PLAIN_INFO, lambda i: i["features"]["observation.state"].update(shape=[5, 2]))),
    ("state names too few", edit_json(PLAIN_INFO, lambda i: i["features"]["observation.state"].update(names=["x"]))),
    ("state names numbers", edit_json(PLAIN_INFO, lambda i: i["features"]["observation.state"].update(
        names=[1, 2, 3, 4, 5]))),
    ("state shape against the data", edit_json(PLAIN_INFO, lambda i: i["features"]["observation.state"].update(
        shape=[4], names=None))),
    ("no data files", lambda ws: shutil.rmtree(ws / "plain/data")),
    ("truncated data", lambda ws: (ws / PLAIN_DATA).write_bytes((ws / PLAIN_DATA).read_bytes()[:300])),
    ("data without action", edit_table(PLAIN_DATA, lambda t: t.drop(["action"]))),
    ("data with a NaN action", edit_table(PLAIN_DATA, replace_column("action", lambda t: pa.array(
        [[float("nan")] * 3] * t.num_rows, pa.list_(pa.float32(), 3))))),
    ("data with a ragged state", edit_table(PLAIN_DATA, replace_column("observation.state", ragged_state))),
]:
    probe(f"import-lerobot {name}", *LEROBOT, setup=setup)
probe("import-lerobot a missing source", "dataset", "import-lerobot", "missing", "--out", "new")
probe("import-lerobot a folder that is not a dataset", "dataset", "import-lerobot", "sentinel", "--out", "new")
probe("import-lerobot into a folder that is not empty", "dataset", "import-lerobot", "plain", "--out", "sentinel")
probe("import-lerobot into a dataset", "dataset", "import-lerobot", "plain", "--out", "ds")
probe("import-lerobot into its source", "dataset", "import-lerobot", "plain", "--out", "plain/copy")
probe("import-lerobot into a file", "dataset", "import-lerobot", "plain", "--out", "sentinel/notes.txt")
PLAIN_WITHOUT_MODE = edit_json(PLAIN_INFO, lambda i: i.update(
    features={k: v for k, v in i["features"].items() if k != "mode"}))
probe("import-lerobot an empty mode name", *LEROBOT[:5], "--mode-name", "", setup=PLAIN_WITHOUT_MODE,
      says="mode table must be")
probe("import-lerobot an empty task name", *LEROBOT, "--task-name", "")
probe("import-lerobot a mode column without a mode table", *LEROBOT[:5], says="give its mode table")
probe("import-lerobot a mode the table does not map", *LEROBOT[:7], says="holds [1], which the mode table")
probe("import-lerobot a mode table without a mode column", *LEROBOT, setup=PLAIN_WITHOUT_MODE,
      says="has no mode feature")
probe("import-lerobot a mode table naming a value twice", *LEROBOT, "--mode", "1=lift:auto", says="twice")
probe("import-lerobot a mode table with a mode of no kind", *LEROBOT[:5], "--mode", "0=reach")
probe("import-lerobot a mode table and a mode name", *LEROBOT, "--mode-name", "x")
probe("import-lerobot a mode column of floats", *LEROBOT, setup=both(
    edit_json(PLAIN_INFO, lambda i: i["features"]["mode"].update(dtype="float32")),
    edit_table(PLAIN_DATA, replace_column("mode", lambda t: pa.array(np.zeros(t.num_rows, np.float32))))))

# adopt: "plain" is what LeRobot's editing tools leave, dipa's columns without meta/dipa.json
ADOPT = ("dataset", "adopt", "--dataset", "plain", "--from", "ds")
for name, setup in [
    ("truncated data", lambda ws: (ws / PLAIN_DATA).write_bytes((ws / PLAIN_DATA).read_bytes()[:300])),
    ("info.json garbage", write(PLAIN_INFO, "{garbage")),
    ("info.json of v2.1", edit_json(PLAIN_INFO, lambda i: i.update(codebase_version="v2.1"))),
    ("the mode feature removed", PLAIN_WITHOUT_MODE),
    ("modes outside the table", edit_table(PLAIN_DATA, replace_column(
        "mode", lambda t: pa.array(np.full(t.num_rows, 9, np.int64))))),
    ("a NaN state", edit_table(PLAIN_DATA, replace_column("observation.state", lambda t: pa.array(
        [[float("nan")] * 5] * t.num_rows, pa.list_(pa.float32(), 5))))),
    ("a ragged state", edit_table(PLAIN_DATA, replace_column("observation.state", ragged_state))),
    ("garbage stats", write("plain/meta/stats.json", "{garbage")),
    ("a link inside", lambda ws: (ws / "plain/meta/notes.json").symlink_to(ws / "sentinel/notes.txt")),
    ("a source with truncated data", lambda ws: (ws / DATA).write_bytes((ws / DATA).read_bytes()[:300])),
]:
    probe(f"adopt a folder with {name}", *ADOPT, setup=setup)
probe("adopt without sources or a sidecar", *ADOPT[:4], says="no meta/dipa.json")
probe("adopt with another dataset's sidecar", *ADOPT[:4],
      setup=lambda ws: shutil.copy(ws / "other/meta/dipa.json", ws / "plain/meta/dipa.json"), says="cannot be adopted")
probe("adopt from sources of two configurations", *ADOPT, "--from", "odd", says="same task configuration")
probe("adopt a dataset from itself", "dataset", "adopt", "--dataset", "ds", "--from", "ds")
probe("adopt a missing folder", "dataset", "adopt", "--dataset", "missing", "--from", "ds")
probe("adopt a folder that is not a dataset", "dataset", "adopt", "--dataset", "sentinel", "--from", "ds")
probe("adopt from a missing source", *ADOPT[:4], "--from", "missing")
probe("adopt from a folder that is not a dataset", *ADOPT[:4], "--from", "sentinel")

VIEW = ("view", "--dataset", "ds", "--episode", "0", "--save")
probe("view an episode that does not exist", *VIEW[:4], "3", "--save", "x.rrd", says="no episode 3")
probe("view a negative episode", *VIEW[:4], "-1", "--save", "x.rrd")
probe("view a missing dataset", "view", "--dataset", "missing", "--episode", "0", "--save", "x.rrd")
probe("view a folder that is not a dataset", "view", "--dataset", "sentinel", "--episode", "0", "--save", "x.rrd")
probe("view saved into the dataset", *VIEW, "ds/meta/x.rrd")
probe("view saved onto a folder", *VIEW, "sentinel")
probe("view saved below a file", *VIEW, "sentinel/notes.txt/x.rrd")
probe("view a dataset with truncated data", *VIEW, "x.rrd",
      setup=lambda ws: (ws / DATA).write_bytes((ws / DATA).read_bytes()[:300]))


# Every reader as strict as validate; special files; journals; templates; the manifest -----

def fifo(rel: str) -> Callable[[Path], None]:
    """``rel`` replaced by a FIFO: opening it for reading would block until a writer comes."""
    def setup(ws: Path) -> None:
        (ws / rel).unlink()
        os.mkfifo(ws / rel)
    return setup


def vectors(name: str, width: int, value: float, dtype=pa.float32()) -> Callable[[Path], None]:
    return data_file(replace_column(name, lambda t: pa.FixedSizeListArray.from_arrays(
        pa.array(np.full(t.num_rows * width, value), dtype), width)))


def column(name: str, value: int) -> Callable[[Path], None]:
    return data_file(replace_column(name, lambda t: pa.array(np.full(t.num_rows, value, np.int64))))


IN_DS = (*COLLECT, "--dataset", "ds")
for name, rel, commands in [("data file", DATA, {"validate": VALIDATE, "collect": IN_DS, "train": TRAIN}),
                            ("tasks.parquet", "ds/meta/tasks.parquet", {"validate": VALIDATE, "collect": IN_DS})]:
    for command, args in commands.items():
        probe(f"{command} with a FIFO for the {name}", *args, setup=fifo(rel), says="FIFO")

for name, setup, says in [
    ("modes outside the table", MODES_OUTSIDE, "not in the mode table"),
    ("an iteration meta/dipa.json does not record", column("iteration", 2), "meta/dipa.json records 1"),
    ("all-NaN actions", vectors("action", 3, float("nan")), "action has NaN"),
    ("+inf states", vectors("observation.state", 3, float("inf")), "observation.state has NaN or infinite"),
    ("episode_index -3", column("episode_index", -3), "episode_index -3 is not an episode"),
    ("episode_index 2**62", column("episode_index", 2**62), f"episode_index {2**62} is not an episode"),
    ("float64 actions", vectors("action", 3, 0.5, pa.float64()), "holds double, expected float32"),
    ("duplicate mode ids in the sidecar", sidecar(lambda m: m["modes"][1].update(id=0)), "mode ids must be 0..M-1"),
]:
    probe(f"collect into a dataset with {name}", *IN_DS, setup=setup, says=says)
    if name != "modes outside the table":  # "train on a dataset with modes outside the table" above
        probe(f"train on a dataset with {name}", *TRAIN, setup=setup, says=says)
probe("update-disturbance on a dataset with an iteration meta/dipa.json does not record", *UPDATE,
      setup=column("iteration", 2), says="meta/dipa.json records 1")
probe("export-mcap a dataset with float64 actions", *EXPORT, setup=vectors("action", 3, 0.5, pa.float64()),
      says="holds double, expected float32")
probe("merge a source with episode_index -3", *MERGE, setup=column("episode_index", -3),
      says="episode_index -3 is not an episode")
probe("evaluate a dataset whose cycle is [0, 5, 0]", *EVALUATE,
      setup=sidecar(lambda m: m.update(cycle=[0, 5, 0])), says="the cycle names a mode that is not in the mode table")

probe("info with a journal that deletes a committed data file", "dataset", "info", "--dataset", "ds",
      setup=write("ds/meta/.dipa-journal.json", json.dumps({"renames": [], "deletes": [DATA.removeprefix("ds/")]})),
      says="nothing of it was applied")
probe("info with a folder in the journal's place", "dataset", "info", "--dataset", "ds",
      setup=lambda ws: (ws / "ds/meta/.dipa-journal.json").mkdir(), says=".dipa-journal.json is a folder")

for name, data_path in [("pointing outside", "../sentinel/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"),
                       ("with attribute access", "data/chunk-{chunk_index.__class__}/file-{file_index:03d}.parquet"),
                       ("malformed", "data/chunk-{chunk_index:03d/file-{file_index:03d}.parquet")]:
    for command, args in [("validate", VALIDATE), ("collect", IN_DS), ("train", TRAIN)]:
        probe(f"{command} with a data_path template {name}", *args,
              setup=info(lambda i, t=data_path: i.update(data_path=t)), says="expected LeRobot's")
probe("validate with a video_path template pointing outside", *VALIDATE,
      setup=info(lambda i: i.update(video_path="../../{video_key}.mp4")), says="expected LeRobot's")
for key, outside in [("data_path", "../sentinel/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"),
                     ("video_path", "../../{video_key}.mp4")]:
    probe(f"adopt a folder whose {key} template points outside", *ADOPT,
          setup=edit_json(PLAIN_INFO, lambda i, k=key, t=outside: i.update({k: t})), says="expected LeRobot's")

for name, change, says in [("of version 99", lambda m: m.update(version=99), "version 99"),
                           ("listing a size of 10**30", lambda m: next(iter(m["files"].values())).update(size=10**30),
                            "not a readable manifest")]:
    probe(f"collect into a dataset with a manifest {name}", *IN_DS, setup=edit_json("ds/meta/manifest.json", change),
          says=says)


def moved_out(rel: str) -> Callable[[Path], None]:
    """``plain/rel`` moved to the sentinel folder, a symbolic link left in its place."""
    def setup(ws: Path) -> None:
        outside = ws / "sentinel" / Path(rel).name
        shutil.move(ws / "plain" / rel, outside)
        (ws / "plain" / rel).symlink_to(outside)
    return setup


for name, rel in [("data file", "data/chunk-000/file-000.parquet"), ("meta/episodes folder", "meta/episodes")]:
    probe(f"import-lerobot a source whose {name} is a link out of it", *LEROBOT, setup=moved_out(rel),
          says="is a symbolic link")


# Second round: tracebacks, values stored unchecked, operator input --------------------------

ROBOT_TASK_WITHOUT_STATE = """\
task = "lerobot_robot"
fps = 10
max_steps = 40
[robot]
type = "so101_follower"
[action]
names = ["x.pos"]
max_step = 1.0
[limits]
low = [-1]
high = [1]
[[modes]]
name = "move"
manual = true
"""
NEW_DS = (*COLLECT, "--dataset", "new")
probe("collect with a lerobot_robot task file without a state table", "collect", "--task-file", "robot.toml",
      "--iter", 1, "--episodes", 1, "--dataset", "new", setup=write("robot.toml", ROBOT_TASK_WITHOUT_STATE),
      says="state")
probe("export-mcap onto /", "export-mcap", "--dataset", "ds", "--out", "/", says="is a folder")
probe("train hidden 65536,65536", *TRAIN, "--hidden", "65536,65536", says="--hidden")
probe("train hidden deeper than a checkpoint holds", *TRAIN, "--hidden", ",".join(["8"] * 17), says="--hidden")
probe("evaluate with a name holding a newline", *EVALUATE, "--name", "ab\ncd", says="--name")
probe("evaluate with a name holding a tab", *EVALUATE, "--name", "ab\tcd", says="--name")
probe("import-mcap a task name leaving the dataset", *IMPORT_NEW, setup=task_meta(name="../../../escape_task"),
      says="task name")
probe("import-mcap mapping operator kind root", *IMPORT_MAPPED, setup=mapping(operator={"kind": "root"}),
      says="operator kind")
probe("import-mcap mapping operator id of 100,000 newlines", *IMPORT_MAPPED,
      setup=mapping(operator={"kind": "human", "id": "\n" * 100_000}), says="operator id")
probe("import-mcap mapping operator id empty", *IMPORT_MAPPED,
      setup=mapping(operator={"kind": "human", "id": ""}), says="operator id")
probe("info with an operator id of 50 MB in the sidecar", "dataset", "info", "--dataset", "ds",
      setup=sidecar(lambda m: m["episodes"][0]["operator"].update(id="x" * (50 << 20))), says="operator id")
probe("validate a task name leaving the dataset in the sidecar", *VALIDATE,
      setup=sidecar(lambda m: m["task"].update(name="../../../escape_task")), says="task name")
probe("collect with an operator id holding a newline", *NEW_DS, "--operator-option", "operator_id=a\nb",
      says="operator id")
for value in ("nan", "inf", "-1"):
    probe(f"collect takeover-margin {value}", *NEW_DS, "--method", "hg-dipa", "--takeover-margin", value,
          says="takeover margin")
probe("report onto /", "report", "--dataset", "ds", "--out", "/", says="--out")
probe("report onto /proc", "report", "--dataset", "ds", "--out", "/proc", says="--out")
probe("report into a folder that is not a report", "report", "--dataset", "ds", "--out", "sentinel", says="--out")
probe("report onto a file", "report", "--dataset", "ds", "--out", "sentinel/notes.txt", says="--out")
probe("run on a Ray address where nothing answers", *RUN, "--out", "study", "--cluster", "ray://127.0.0.1:9")
probe("train a dataset that records no method", *TRAIN, setup=sidecar(lambda m: m.update(method=None)),
      says="records no method")


def fifo_at(rel: str) -> Callable[[Path], None]:
    return lambda ws: os.mkfifo(ws / rel)


HUMAN = (*NEW_DS, "--operator", "human")
probe("collect with events repeating a press 10**12 times", *HUMAN, "--operator-option", "events=ev.json",
      setup=write("ev.json", json.dumps([{"step": 0, "key": "RIGHT", "repeat": 10**12}])), says="repeat")
for name, option, setup in [("events", "events=ev.json", fifo_at("ev.json")), ("events", "events=/dev/zero", None),
                            ("key map", "keys=keys.json", fifo_at("keys.json")), ("key map", "keys=/dev/zero", None)]:
    what = "a FIFO" if setup else "/dev/zero"
    probe(f"collect with {what} for the {name}", *HUMAN, "--operator-option", option, setup=setup)
probe("collect with a FIFO for the task file", "collect", "--task-file", "task.toml", "--iter", 1, "--episodes", 1,
      "--dataset", "new", setup=fifo_at("task.toml"))
probe("collect with /dev/zero for the task file", "collect", "--task-file", "/dev/zero", "--iter", 1,
      "--episodes", 1, "--dataset", "new")
LABEL = ("dataset", "label-modes", "plain", "--out", "new", "--rules")
probe("label-modes with a FIFO for the rules", *LABEL, "rules.toml", setup=fifo_at("rules.toml"))
probe("label-modes with /dev/zero for the rules", *LABEL, "/dev/zero")

# /proc: a folder of the kernel's, files that say they are empty and may block or give without end
for proc in ("/proc", "/proc/self"):
    for command, args in [("collect", (*COLLECT, "--dataset", proc)),
                          ("train", ("train", "--dataset", proc, "--iter", 1, "--seeds", 1, "--epochs", 1)),
                          ("update-disturbance", ("update-disturbance", "--dataset", proc, "--iter", 1)),
                          ("evaluate", ("evaluate", "--dataset", proc, "--iter", 1, "--test-episodes", 1)),
                          ("report", ("report", "--dataset", proc)),
                          ("report --experiment", ("report", "--experiment", proc)),
                          ("export-mcap", ("export-mcap", "--dataset", proc, "--out", "out.mcap")),
                          ("import-mcap", ("import-mcap", "rec.mcap", "--dataset", proc, "--iter", 1)),
                          ("view", ("view", "--dataset", proc, "--episode", 0, "--save", "x.rrd")),
                          ("validate", ("dataset", "validate", "--dataset", proc))]:
        probe(f"{command} with --dataset {proc}", *args)
    for command, args in [("export-mcap", ("export-mcap", "--dataset", "ds", "--out", proc)),
                          ("view --save", (*VIEW, proc)), ("run", (*RUN, "--out", proc))]:
        probe(f"{command} onto {proc}", *args)
probe("report onto /proc/self", "report", "--dataset", "ds", "--out", "/proc/self", says="--out")
for name, target in [("a file of /proc", "/proc/version"), ("a new file in /proc", "/proc/dipa-probe")]:
    probe(f"export-mcap onto {name}", *EXPORT[:4], target, says="cannot be written")
    probe(f"view saved onto {name}", *VIEW, target, says="cannot be written")
probe("import-mcap a file of /proc", "import-mcap", "/proc/version", "--dataset", "new", "--iter", 1,
      says="is empty")
probe("import-mcap an empty file", "import-mcap", "empty.mcap", "--dataset", "new", "--iter", 1,
      setup=write("empty.mcap", b""), says="is empty")


# The check ---------------------------------------------------------------------------------

DEADLINE_S = 20


class DeadlineExceeded(Exception):
    """A refusal takes milliseconds: a probe still running is doing unbounded work."""


def invoke_with_deadline(args: list[str]):
    def expire(signum, frame):
        raise DeadlineExceeded(f"still running after {DEADLINE_S} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(DEADLINE_S)
    try:
        return CliRunner().invoke(cli, args)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


@pytest.mark.parametrize("case", [pytest.param(p, id=p.name) for p in PROBES])
def test_hostile_input_is_one_line_exit_2_and_changes_nothing(case: Probe, template, tmp_path, monkeypatch):
    ws = tmp_path / "ws"
    shutil.copytree(template, ws)
    if case.setup:
        case.setup(ws)
    monkeypatch.chdir(ws)  # default output folders (datasets/...) land in the workspace too
    before = snapshot(ws)
    result = invoke_with_deadline(list(case.args))
    trace = "".join(traceback.format_exception(*result.exc_info)) if result.exc_info else ""
    assert isinstance(result.exception, SystemExit), trace
    assert result.exit_code == 2, (result.stdout, result.stderr)
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr
    if case.says:
        assert case.says in lines[0]
    assert snapshot(ws) == before


def test_the_probes_cover_every_class():
    commands = {p.args[0] if p.args[0] != "dataset" else " ".join(p.args[:2]) for p in PROBES}
    assert {"collect", "run", "train", "evaluate", "update-disturbance", "import-mcap", "export-mcap",
            "dataset validate", "dataset merge", "dataset import-lerobot"} <= commands
    assert len(PROBES) >= 400


@pytest.mark.parametrize("setup", [
    task_meta(name="teleop", fps="30"),
    recording("bad.mcap", message=late(5)),
    recording("bad.mcap", task=lambda t: t.update(name="teleop", modes=json.dumps(REACH_MODES + [
        {"id": 2, "name": "hold", "manual": False}]), cycle="[0, 1, 2]")),
], ids=["a task not installed here, at 30 fps", "a last frame five seconds late", "a mode the data never uses"])
def test_an_odd_but_sound_recording_imports_into_a_valid_dataset(setup, template, tmp_path, monkeypatch):
    from dipa_cli.dataset.validate import validate

    ws = tmp_path / "ws"
    shutil.copytree(template, ws)
    setup(ws)
    monkeypatch.chdir(ws)
    result = CliRunner().invoke(cli, ["import-mcap", "bad.mcap", "--dataset", "new", "--iter", "1"])
    assert result.exit_code == 0, result.output
    assert validate(ws / "new") == []


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=300))
def test_a_name_is_refused_in_one_line_or_is_one_plain_entry_of_its_folder(name):
    from dipa_cli.dataset.paths import NAME_MAX, check_name
    from dipa_cli.errors import DatasetError

    try:
        check_name(name, "--name")
    except DatasetError as err:
        assert "\n" not in str(err)
        return
    assert name.isprintable() and "/" not in name and not name.startswith(".")
    assert len(name.encode()) <= NAME_MAX
    with tempfile.TemporaryDirectory() as folder:
        (Path(folder) / name).mkdir()
        assert [p.name for p in Path(folder).iterdir()] == [name]


def test_train_refuses_a_dataset_that_records_no_method_before_importing_torch(template, tmp_path):
    shutil.copytree(template / "ds", tmp_path / "ds")
    sidecar(lambda m: m.update(method=None))(tmp_path)
    code = ("import atexit, runpy, sys; atexit.register(lambda: print('torch imported:', 'torch' in sys.modules, "
            "file=sys.stderr)); sys.argv[0] = 'dipa'; runpy.run_module('dipa_cli', run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", code, "train", "--dataset", str(tmp_path / "ds"), "--iter", "1"],
                          capture_output=True, text=True, timeout=120)
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and len(lines) == 2, proc.stderr
    assert lines[0].startswith("error: ") and "records no method" in lines[0]
    assert lines[1] == "torch imported: False"
