"""MCAP out: a dataset's episodes as a recording Foxglove can play.

Export: every selected episode on JSON-schema channels with JSON messages, one message per
frame on each of

| topic              | message                                                        |
|--------------------|----------------------------------------------------------------|
| /dipa/state        | {episode_index, frame_index, values: [state]}                   |
| /dipa/action       | {episode_index, frame_index, values: [clean action]}            |
| /dipa/disturbance  | {episode_index, frame_index, values: [ε]}                       |
| /dipa/mode         | {episode_index, frame_index, mode, name, manual}                |
| /dipa/iteration    | {episode_index, frame_index, iteration}                         |
| /dipa/success      | {episode_index, frame_index, success: true}                     |
| /dipa/camera/NAME  | foxglove.CompressedImage + episode_index, frame_index            |

``/dipa/success`` has its message only at the last frame of a successful episode. A
``/dipa/camera/NAME`` message is one of that camera stream's decoded frames: a
foxglove.CompressedImage {timestamp, frame_id, data (base64), format: "png"} with the
episode_index and frame_index added.

Frame t of an episode is logged ``t / fps`` after the episode's start; the first episode
starts at time 0 and each next one a second after the previous one ends. Metadata records
``dipa.task`` (task, configuration, method, mode table, names, fps), ``dipa.sigma_history`` and
``dipa.episodes`` (the exported episodes' provenance) hold the rest, as JSON strings.

The way back is ``mcap_import``.
"""

from __future__ import annotations

import base64
import io
import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from dipa_cli.dataset import layout, paths
from dipa_cli.dataset.dataset import DipaDataset
from dipa_cli.dataset.storage import new_temporary
from dipa_cli.dataset.validate import check_valid
from dipa_cli.errors import DatasetError

STATE_TOPIC, ACTION_TOPIC, DISTURBANCE_TOPIC = "/dipa/state", "/dipa/action", "/dipa/disturbance"
MODE_TOPIC, ITERATION_TOPIC, SUCCESS_TOPIC = "/dipa/mode", "/dipa/iteration", "/dipa/success"
CAMERA_TOPIC = "/dipa/camera/{camera}"
EPISODE_GAP_NS = 1_000_000_000


def frame_time_ns(frame: int | np.ndarray, fps: int):
    """Nanoseconds from an episode's start to its frame ``frame``, rounded to the nanosecond."""
    return (np.asarray(frame, np.int64) * 1_000_000_000 + fps // 2) // fps


def _schema(title: str, value: dict) -> bytes:
    return json.dumps({"title": title, "type": "object", "properties": {
        "episode_index": {"type": "integer"}, "frame_index": {"type": "integer"}, **value}}).encode()


def _vector(names: list[str], what: str) -> dict:
    return {"values": {"type": "array", "items": {"type": "number"},
                       "description": f"{what}: {', '.join(names)}"}}


def _register_channels(writer, ds: DipaDataset) -> dict[str, int]:
    channels = {}
    for topic, title, value in (
            (STATE_TOPIC, "dipa.State", _vector(ds.state_names, "observation.state")),
            (ACTION_TOPIC, "dipa.Action", _vector(ds.action_names, "the operator's clean action")),
            (DISTURBANCE_TOPIC, "dipa.Disturbance", _vector(ds.action_names, "ε added on manual steps")),
            (MODE_TOPIC, "dipa.Mode", {"mode": {"type": "integer"}, "name": {"type": "string"},
                                       "manual": {"type": "boolean"}}),
            (ITERATION_TOPIC, "dipa.Iteration", {"iteration": {"type": "integer"}}),
            (SUCCESS_TOPIC, "dipa.Success", {"success": {"type": "boolean"}})):
        schema = writer.register_schema(name=title, encoding="jsonschema", data=_schema(title, value))
        channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=schema)
    if ds.video_keys:
        schema = writer.register_schema(name="foxglove.CompressedImage", encoding="jsonschema",
                                        data=_schema("foxglove.CompressedImage", _COMPRESSED_IMAGE))
        for key in ds.video_keys:
            channels[key] = writer.register_channel(topic=CAMERA_TOPIC.format(camera=layout.camera_of(key)),
                                                    message_encoding="json", schema_id=schema)
    return channels


_COMPRESSED_IMAGE = {
    "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
    "frame_id": {"type": "string"},
    "data": {"type": "string", "contentEncoding": "base64"},
    "format": {"type": "string"},
}
"""Foxglove's CompressedImage in its JSON encoding (bytes as base64)."""


def _png(frame: np.ndarray) -> str:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


def _write_metadata(writer, ds: DipaDataset, exported: list[dict]) -> None:
    as_json = lambda v: json.dumps(v, sort_keys=True)  # noqa: E731
    writer.add_metadata("dipa.task", {
        "name": ds.task_name, "config": as_json(ds.task_config), "method": as_json(ds.method),
        "modes": as_json(ds.modes), "cycle": as_json(ds.cycle), "state_names": as_json(ds.state_names),
        "environment_state_names": as_json(ds.environment_state_names),
        "action_names": as_json(ds.action_names), "fps": str(ds.fps), "robot_type": as_json(ds.robot_type),
        **({"cameras": as_json({layout.camera_of(k): ds.camera_shape(k)[:2] for k in ds.video_keys})}
           if ds.video_keys else {})})
    writer.add_metadata("dipa.sigma_history", {"json": as_json(ds.sigma_history)})
    writer.add_metadata("dipa.episodes", {"json": as_json(exported)})


def export_mcap(root: str | Path, out: str | Path, episodes: Sequence[int] | None = None) -> int:
    """Write episodes of the dataset at ``root`` (default: all) to the MCAP file ``out``
    (replaced atomically); returns the number of episodes written."""
    from importlib.metadata import version

    from mcap.writer import CompressionType, Writer

    check_valid(root)  # an export must not carry over what validate rejects
    ds = DipaDataset.open(root)
    out = paths.check_recording_target(out, ds.root, "--out names the .mcap file")
    wanted = set(range(ds.num_episodes)) if episodes is None else {int(e) for e in episodes}
    missing = sorted(e for e in wanted if not 0 <= e < ds.num_episodes)
    if missing:
        raise DatasetError(f"{root} has episodes 0..{ds.num_episodes - 1}; no episode {missing[0]}")
    modes = {m["id"]: m for m in ds.modes}
    entries = {e["episode_index"]: e for e in ds.episodes_meta}
    tmp = new_temporary(out)
    exported = []
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"dipa {version('dipa')}")
            channels = _register_channels(writer, ds)

            def put(topic: str, time_ns: int, message: dict) -> None:
                writer.add_message(channel_id=channels[topic], log_time=time_ns, publish_time=time_ns,
                                   data=json.dumps(message).encode())

            start = 0
            for ep in ds.iter_episodes():
                if ep.index not in wanted:
                    continue
                times = (start + frame_time_ns(np.arange(len(ep)), ds.fps)).tolist()
                state, action, eps = ep.state.tolist(), ep.action.tolist(), ep.disturbance.tolist()
                for t, time_ns in enumerate(times):
                    head = {"episode_index": ep.index, "frame_index": t}
                    mode = modes[int(ep.mode[t])]
                    put(STATE_TOPIC, time_ns, {**head, "values": state[t]})
                    put(ACTION_TOPIC, time_ns, {**head, "values": action[t]})
                    put(DISTURBANCE_TOPIC, time_ns, {**head, "values": eps[t]})
                    put(MODE_TOPIC, time_ns, {**head, "mode": mode["id"], "name": mode["name"],
                                              "manual": mode["manual"]})
                    put(ITERATION_TOPIC, time_ns, {**head, "iteration": ep.iteration})
                for key in ds.video_keys:
                    camera = layout.camera_of(key)
                    for t, frame in enumerate(ds.episode_frames(ep, key)):
                        put(key, times[t], {"episode_index": ep.index, "frame_index": t, "frame_id": camera,
                                            "timestamp": {"sec": times[t] // 10**9, "nsec": times[t] % 10**9},
                                            "data": _png(frame), "format": "png"})
                if ep.success:
                    put(SUCCESS_TOPIC, times[-1], {"episode_index": ep.index, "frame_index": len(ep) - 1,
                                                   "success": True})
                exported.append(entries[ep.index])
                start = times[-1] + EPISODE_GAP_NS
            _write_metadata(writer, ds, exported)
            writer.finish()
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return len(exported)
