"""MCAP in: robot teleop recordings (and dipa's own exports, ``mcap_export``) as dataset episodes.

Import: a mapping (JSON, see ``load_mapping``) names the topic and field(s) of the state, the
commanded action and the mode, optionally the disturbance, success events and an episode
counter. Messages are JSON (``json``) or ROS 2 CDR (``ros2``, decoded by mcap-ros2-support).
Each episode is resampled to the dataset's fps on a grid that starts when state, action and
mode have all been received and ends at the last of them to end: the mode, the episode and
the action are held (zero-order hold: a command holds until the next one), the state is
interpolated linearly by default; ``"interpolation": "hold" | "linear"`` per vector stream
overrides. The disturbance is zero on automatic steps (the automation drives there). A
recording of dipa's own export comes back with the same values. ``"images": {"NAME": {"topic":
...}}`` maps compressed-image topics (foxglove.CompressedImage or sensor_msgs/CompressedImage
style: ``data`` and ``format``, PNG or JPEG) to the dataset's cameras, held at each frame like
the mode; they are encoded into video features again (within the codec's tolerance of the
exported frames, which are lossless PNG).
"""

from __future__ import annotations

import base64
import io
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, BinaryIO, Callable, Sequence

import numpy as np

from dipa_cli import limits
from dipa_cli.convert.mcap_export import (
    ACTION_TOPIC,
    CAMERA_TOPIC,
    DISTURBANCE_TOPIC,
    MODE_TOPIC,
    STATE_TOPIC,
    SUCCESS_TOPIC,
    frame_time_ns,
)
from dipa_cli.dataset import layout, paths, rules
from dipa_cli.dataset.dataset import DatasetSpec, DipaDataset
from dipa_cli.dataset.episode import IMPORTED, Episode
from dipa_cli.dataset.storage import new_folder
from dipa_cli.dataset.validate import check_valid, spec_problems
from dipa_cli.errors import DatasetError, DipaError
from dipa_cli.limits import check_range
from dipa_cli.operators.registry import available_operators

IMAGE_FORMATS = {"png": "PNG", "jpeg": "JPEG", "jpg": "JPEG"}
"""A compressed image's ``format`` → the decoder (Pillow's name) dipa reads it with."""
ENCODINGS = {"json": "json", "ros2": "cdr"}
"""Mapping encoding → MCAP message encoding."""
INTERPOLATIONS = ("hold", "linear")


class RecordingError(DipaError):
    """An MCAP recording or its mapping cannot be turned into episodes."""


# Mapping ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Stream:
    """Where one per-step quantity is in the recording."""

    topic: str
    fields: tuple[str, ...] | None
    """Dotted paths into a message (``pose.position.x``, ``values.0``); one path may hold a
    list; several paths are scalars put together. None: the message itself (press events)."""
    interpolation: str = "hold"
    presses: bool = False
    """Mode only: each press (a message, or a rise of ``fields`` from false to true) advances
    the mode along the cycle, instead of the field holding the mode id."""


@dataclass(frozen=True)
class Mapping:
    encoding: str
    state: Stream
    action: Stream
    mode: Stream
    disturbance: Stream | None = None
    success: Stream | None = None
    episode: Stream | None = None
    task: dict | None = None
    """``{"name", "config", "method"}``: the dataset to create when it does not exist."""
    operator_kind: str = "human"
    operator_id: str | None = None
    images: dict[str, Stream] | None = None
    """Camera name → its compressed-image topic (``fields``: the data and the format fields)."""

    @property
    def streams(self) -> dict[str, Stream]:
        return {name: s for name in ("state", "action", "mode", "disturbance", "success", "episode")
                if (s := getattr(self, name)) is not None}

    @property
    def topics(self) -> list[str]:
        return sorted({s.topic for s in [*self.streams.values(), *(self.images or {}).values()]})


_STREAM_DEFAULTS = {"state": "linear", "action": "hold", "disturbance": "hold"}


def _stream(where: str, name: str, raw) -> Stream:
    if not isinstance(raw, dict) or not isinstance(raw.get("topic"), str):
        raise RecordingError(f"{where}: {name} needs {{\"topic\": ..., \"field\": ...}}")
    allowed = {"topic", "field", "fields"} | ({"interpolation"} if name in _STREAM_DEFAULTS else set()) \
        | ({"as"} if name == "mode" else set())
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise RecordingError(f"{where}: {name} has unknown keys {unknown}; it takes {sorted(allowed)}")
    presses = raw.get("as", "value") == "presses"
    if raw.get("as", "value") not in ("value", "presses"):
        raise RecordingError(f"{where}: mode \"as\" must be \"value\" or \"presses\", not {raw['as']!r}")
    if "field" in raw and "fields" in raw:
        raise RecordingError(f"{where}: {name} has both \"field\" and \"fields\"; give one")
    fields = [raw["field"]] if "field" in raw else raw.get("fields")
    if fields is None and not presses:
        raise RecordingError(f"{where}: {name} names no \"field\"")
    if fields is not None and (not isinstance(fields, list) or not fields
                               or not all(isinstance(f, str) and f for f in fields)):
        raise RecordingError(f"{where}: {name} fields must be non-empty strings")
    interpolation = raw.get("interpolation", _STREAM_DEFAULTS.get(name, "hold"))
    if interpolation not in INTERPOLATIONS:
        raise RecordingError(f"{where}: {name} interpolation must be one of {INTERPOLATIONS}, not {interpolation!r}")
    return Stream(topic=raw["topic"], fields=None if fields is None else tuple(fields),
                  interpolation=interpolation, presses=presses)


def load_mapping(path: str | Path) -> Mapping:
    """Read and check a mapping file::

        {"encoding": "json",
         "state":  {"topic": "/robot/state", "field": "position"},
         "action": {"topic": "/teleop/cmd", "fields": ["linear.x", "linear.y", "linear.z"]},
         "mode":   {"topic": "/teleop/mode_button", "field": "pressed", "as": "presses"},
         "disturbance": {"topic": ..., "field": ...},      optional
         "success": {"topic": ..., "field": ...},          optional: a true value ends in success
         "episode": {"topic": ..., "field": ...},          optional: a new value starts an episode
         "images": {"front": {"topic": "/camera/front/compressed"}},   optional: camera → CompressedImage topic
         "task": {"name": "reach", "config": {}, "method": "dipa"},   to create the dataset
         "operator": {"kind": "human", "id": "alice"}}
    """
    try:
        raw = paths.read_json(Path(path), limits.MAX_MAPPING_BYTES)
    except DatasetError as err:
        raise RecordingError(f"mapping {err}") from None
    where = f"mapping {path}"
    if not isinstance(raw, dict):
        raise RecordingError(f"{where}: expected a JSON object")
    known = {"encoding", "state", "action", "mode", "disturbance", "success", "episode", "task", "operator", "images"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise RecordingError(f"{where}: unknown keys {unknown}; it takes {sorted(known)}")
    missing = [k for k in ("encoding", "state", "action", "mode") if k not in raw]
    if missing:
        raise RecordingError(f"{where}: {', '.join(missing)} missing")
    if not isinstance(raw["encoding"], str) or raw["encoding"] not in ENCODINGS:
        raise RecordingError(f"{where}: unknown encoding {raw['encoding']!r}; dipa reads {', '.join(ENCODINGS)}")
    task = raw.get("task")
    if task is not None and (not isinstance(task, dict) or not isinstance(task.get("name"), str)
                             or not isinstance(task.get("config", {}), dict)
                             or set(task) - {"name", "config", "method"}):
        raise RecordingError(f"{where}: task must be {{\"name\": str, \"config\": {{...}}, \"method\": str}}")
    operator = raw.get("operator", {})
    if not isinstance(operator, dict):
        raise RecordingError(f"{where}: operator must be {{\"kind\": an operator kind such as human, \"id\": str}}")
    kind = operator.get("kind", "human")
    problems = rules.provenance_problems(operator_kind=kind, operator_id=operator.get("id"))
    if problems:
        raise RecordingError(f"{where}: operator: {problems[0]}")
    kinds = {*available_operators(), IMPORTED}
    if kind not in kinds:
        raise RecordingError(f"{where}: operator: the operator kind {kind!r} is not one installed here; "
                             f"kinds: {', '.join(sorted(kinds))}")
    streams = {name: _stream(where, name, raw[name]) for name in ("state", "action", "mode") + tuple(
        n for n in ("disturbance", "success", "episode") if n in raw)}
    images = raw.get("images")
    if images is not None:
        if not (isinstance(images, dict) and all(isinstance(c, str) and layout.CAMERA_NAME.match(c)
                                                 and isinstance(v, dict) and set(v) == {"topic"}
                                                 and isinstance(v["topic"], str) for c, v in images.items())):
            raise RecordingError(f"{where}: images must be {{\"<camera>\": {{\"topic\": ...}}}} with camera names "
                                 f"of letters, digits, '_' and '-'")
        images = {c: Stream(topic=v["topic"], fields=("data", "format")) for c, v in images.items()}
    return Mapping(encoding=raw["encoding"], task=task, operator_kind=operator.get("kind", "human"),
                   operator_id=operator.get("id"), images=images, **streams)


def dipa_export_mapping(cameras: Sequence[str] = ()) -> Mapping:
    """The mapping that reads back a file written by ``export_mcap`` (with these cameras)."""
    field = lambda topic, name: Stream(topic=topic, fields=(name,))  # noqa: E731
    return Mapping(encoding="json", state=replace(field(STATE_TOPIC, "values"), interpolation="linear"),
                   action=field(ACTION_TOPIC, "values"), mode=field(MODE_TOPIC, "mode"),
                   disturbance=field(DISTURBANCE_TOPIC, "values"), success=field(SUCCESS_TOPIC, "success"),
                   episode=field(STATE_TOPIC, "episode_index"), operator_kind=IMPORTED,
                   images={c: Stream(topic=CAMERA_TOPIC.format(camera=c), fields=("data", "format"))
                           for c in cameras} or None)


def _exported_cameras(metadata: dict[str, dict], path: Path) -> dict[str, tuple[int, int]]:
    """Camera name → (height, width) that a dipa export's ``dipa.task`` metadata records."""
    raw = metadata.get("dipa.task", {}).get("cameras")
    if raw is None:
        return {}
    try:
        cameras = json.loads(raw)
    except ValueError:
        cameras = None
    if not (isinstance(cameras, dict) and all(
            isinstance(c, str) and layout.CAMERA_NAME.match(c) and isinstance(hw, list) and len(hw) == 2
            and all(type(v) is int for v in hw) for c, hw in cameras.items())):
        raise RecordingError(f"{path}: its dipa.task metadata names cameras that are not name → [height, width]")
    return {c: (hw[0], hw[1]) for c, hw in cameras.items()}


# Reading ---------------------------------------------------------------------------------

class _JsonDecoderFactory:
    def decoder_for(self, message_encoding: str, schema):
        return json.loads if message_encoding == "json" else None


def _field_names(message) -> list[str]:
    if isinstance(message, dict):
        return list(message)
    return list(getattr(message, "__dict__", {}))


def _get(message, path: str):
    value = message
    for part in path.split("."):
        if isinstance(value, dict):
            value = value[part]
        elif isinstance(value, (list, tuple)) or (hasattr(value, "__getitem__") and part.isdigit()):
            value = value[int(part)]
        else:
            value = getattr(value, part)
    return value


@dataclass
class _Samples:
    times: np.ndarray   # (n,) int64 ns, ascending
    values: np.ndarray  # (n,) or (n, width)


def _read(path: Path, choose: Callable[[dict[str, dict]], Mapping]
          ) -> tuple[dict[str, list[tuple[int, Any]]], dict[str, dict], Mapping]:
    """The metadata records, the mapping ``choose`` picks for them, and the decoded messages
    per mapped topic as (log time, message) in log-time order."""
    with paths.open_regular(Path(path)) as f:  # opened once: what was checked is what is read
        return _read_from(f, path, choose)


def _read_from(f: BinaryIO, path: Path, choose: Callable[[dict[str, dict]], Mapping]
               ) -> tuple[dict[str, list[tuple[int, Any]]], dict[str, dict], Mapping]:
    from mcap.reader import make_reader

    damaged = f"{path} is not a complete MCAP file (truncated or damaged"
    try:
        metadata = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    except OSError:
        raise
    except Exception as err:
        detail = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise RecordingError(f"{damaged}: {detail}); `mcap recover` from the mcap CLI can salvage "
                             f"the complete part of a recording cut short") from None
    mapping = choose(metadata)
    topics = mapping.topics
    factories: list = [_JsonDecoderFactory()]
    if mapping.encoding == "ros2":
        try:
            from mcap_ros2.decoder import DecoderFactory
        except ImportError:
            raise RecordingError("ROS 2 recordings need mcap-ros2-support: pip install mcap-ros2-support") from None
        factories.append(DecoderFactory())
    messages: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
    try:
        f.seek(0)
        reader = make_reader(f, decoder_factories=factories)
        summary = reader.get_summary()
        if summary is None:
            raise RecordingError(f"{damaged}: it has no summary section)")
        unpacked = sum(c.uncompressed_size for c in summary.chunk_indexes)
        if unpacked > limits.MAX_RECORDING_BYTES:
            raise RecordingError(f"{path} unpacks to {unpacked} bytes; dipa reads recordings of at most "
                                 f"{limits.MAX_RECORDING_BYTES}")
        channels = {c.topic: c for c in summary.channels.values()}
        absent = [t for t in topics if t not in channels]
        if absent:
            have = ", ".join(sorted(channels)[:12]) or "none"
            raise RecordingError(f"{path} has no topic {absent[0]} (its topics: {have})")
        want = ENCODINGS[mapping.encoding]
        for topic in topics:
            got = channels[topic].message_encoding
            if got != want:
                raise RecordingError(f"{path}: topic {topic} has message encoding {got!r}, but the mapping "
                                     f"says {mapping.encoding} ({want}); dipa reads "
                                     + ", ".join(f"{k} ({v})" for k, v in ENCODINGS.items()))
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=topics, log_time_order=True):
            messages[channel.topic].append((message.log_time, decoded))
    except (RecordingError, OSError):
        raise
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise RecordingError(f"{path}: a message is not valid JSON: {err}") from None
    # A foreign, possibly truncated file makes the reader fail in many ways (McapError,
    # struct.error, decompression errors): each one means the file cannot be read.
    except Exception as err:
        detail = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise RecordingError(f"{damaged}: {detail}); `mcap recover` from the mcap CLI can salvage "
                             f"the complete part of a recording cut short") from None
    return messages, metadata, mapping


def _declared_environment(task: dict) -> list[str]:
    """For a recording exported before datasets split the state: the installed task's
    environment state names for its configuration (none for a task not installed here)."""
    return list(_installed_task(task, "environment_state_names", ()))


def _installed_task(task: dict, attribute: str, default):
    """For a recording exported before dipa recorded it: ``attribute`` of the installed task
    configured as recorded (``default`` for a task not installed here)."""
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import available_tasks, task_from_config

    if task["name"] not in available_tasks():
        return default
    try:
        return getattr(task_from_config(task["name"], json.loads(task["config"])), attribute)
    except TaskConfigError:
        return default  # spec_problems reports the configuration


def recording_spec(metadata: dict[str, dict], path: Path) -> DatasetSpec:
    """The dataset layout a dipa export records in its ``dipa.task`` metadata."""
    task = metadata.get("dipa.task")
    if task is None:
        raise RecordingError(f"{path} was not written by `dipa export-mcap` (no dipa.task metadata); "
                             f"give a mapping with --map")
    try:
        spec = DatasetSpec(task_name=task["name"], task_config=json.loads(task["config"]),
                           modes=json.loads(task["modes"]), cycle=json.loads(task["cycle"]),
                           state_names=json.loads(task["state_names"]),
                           action_names=json.loads(task["action_names"]), fps=int(task["fps"]),
                           method=json.loads(task["method"]),
                           environment_state_names=json.loads(task["environment_state_names"])
                           if "environment_state_names" in task else _declared_environment(task),
                           robot_type=json.loads(task["robot_type"]) if "robot_type" in task
                           else _installed_task(task, "robot_type", None))
    except (KeyError, ValueError, TypeError, RecursionError) as err:
        raise RecordingError(f"{path}: its dipa.task metadata is incomplete ({str(err)[:160]})") from None
    problems = spec_problems(spec)
    if problems:
        raise RecordingError(f"{path}: its dipa.task metadata describes no valid dataset: {problems[0]}")
    return spec


def _extract(name: str, stream: Stream, messages: list[tuple[int, Any]]) -> _Samples:
    rows = []
    for n, (_, message) in enumerate(messages):
        if stream.fields is None:
            rows.append(1.0)
            continue
        parts = []
        for f in stream.fields:
            try:
                parts.append(_get(message, f))
            except (KeyError, IndexError, AttributeError, TypeError, ValueError):
                raise RecordingError(f"mapping: {name}: field {f!r} is not in the messages on {stream.topic} "
                                     f"(message {n} has fields {', '.join(_field_names(message)) or 'none'})"
                                     ) from None
        rows.append(parts[0] if len(parts) == 1 else parts)
    times = np.array([t for t, _ in messages], np.int64)
    try:
        values = np.array(rows, dtype=object if name == "episode" else np.float64)
    except (ValueError, TypeError):
        raise RecordingError(f"mapping: {name}: the values on {stream.topic} are not numbers of one width") from None
    if name in ("state", "action", "disturbance"):
        values = values.reshape(len(rows), -1 if rows else 0)
    elif values.ndim != 1 or (name == "episode" and not all(type(v) in (int, float, str, bool) for v in rows)):
        raise RecordingError(f"mapping: {name}: the field on {stream.topic} holds a list or an object, not one value")
    return _Samples(times, values)


def _sample(samples: _Samples, grid: np.ndarray, interpolation: str) -> np.ndarray:
    """Values at ``grid`` (int64 ns): zero-order hold or linear, holding the last value; zero
    where the grid precedes every sample (an optional stream that starts late)."""
    index = np.searchsorted(samples.times, grid, side="right") - 1
    if interpolation == "hold" or len(samples.times) < 2:
        held = samples.values[np.clip(index, 0, None)]
        held[index < 0] = 0
        return held
    origin = grid[0]  # relative times: epoch nanoseconds do not fit a float64 exactly
    x, xp = (grid - origin).astype(np.float64), (samples.times - origin).astype(np.float64)
    return np.stack([np.interp(x, xp, samples.values[:, d]) for d in range(samples.values.shape[1])], axis=1)


def _window(samples: _Samples, lo: int, hi: int) -> _Samples:
    keep = (samples.times >= lo) & (samples.times < hi)
    return _Samples(samples.times[keep], samples.values[keep])


def _steps(duration_ns: int, fps: int) -> int:
    """How many frames, at ``frame_time_ns`` offsets, fit in ``duration_ns`` (ends included)."""
    whole = duration_ns * fps // 10**9
    return whole + 1 + int(frame_time_ns(whole + 1, fps) <= duration_ns)


def episodes_from(path: Path, messages: dict[str, list[tuple[int, Any]]], mapping: Mapping,
                  target: DatasetSpec, iteration: int, cameras: dict[str, tuple[int, int]] | None = None
                  ) -> list[Episode]:
    """The recording's episodes, resampled to the target dataset's fps and checked against its
    layout, with frames of ``cameras`` (name → (height, width), those of ``mapping.images``)."""
    cameras = cameras or {}
    images = mapping.images or {}
    if set(images) != set(cameras):
        raise RecordingError(f"the dataset records {_names(cameras)}, the recording's mapped image topics "
                             f"give {_names(images)}")
    image_times = {c: np.array([t for t, _ in messages[s.topic]], np.int64) for c, s in images.items()}
    samples = {name: _extract(name, s, messages[s.topic]) for name, s in mapping.streams.items()}
    widths = {"state": len(target.state_names), "action": len(target.action_names),
              "disturbance": len(target.action_names)}
    for name, width in widths.items():
        if name in samples and len(samples[name].times) and samples[name].values.shape[1] != width:
            raise RecordingError(f"mapping: {name}: messages on {mapping.streams[name].topic} give "
                                 f"{samples[name].values.shape[1]} values, the dataset's "
                                 f"{'state' if name == 'state' else 'action'} has {width}")
    mode_ids = {m["id"] for m in target.modes}
    manual = [m["id"] for m in target.modes if m["manual"]]
    if not mapping.mode.presses:
        bad = sorted(set(samples["mode"].values.tolist()) - mode_ids)
        if bad:
            raise RecordingError(f"mapping: mode: the values on {mapping.mode.topic} include {bad[0]:g}, "
                                 f"not a mode of the dataset ({sorted(mode_ids)})")

    never = np.iinfo(np.int64)
    if "episode" in samples and len(samples["episode"].times):
        ep_times, ep_values = samples["episode"].times, samples["episode"].values
        starts = ep_times[np.r_[True, ep_values[1:] != ep_values[:-1]]]
        windows = list(zip(starts.tolist(), starts[1:].tolist() + [never.max]))
    else:
        windows = [(never.min, never.max)]
    required = ["state", "action"] + ([] if mapping.mode.presses else ["mode"])
    operator_id = mapping.operator_id or f"mcap:{path.stem}"
    if len(windows) > limits.MAX_EPISODES:
        raise RecordingError(f"{path} holds {len(windows)} episodes; dipa imports at most {limits.MAX_EPISODES}")
    episodes = []
    total = 0
    for number, (lo, hi) in enumerate(windows):
        part = {name: _window(s, lo, hi) for name, s in samples.items()}
        for name in required:
            if len(part[name].times) == 0:
                raise RecordingError(f"{path}: episode {number} has no {name} messages "
                                     f"(on {mapping.streams[name].topic})")
        start = max(int(part[name].times[0]) for name in required)
        end = min(int(part[name].times[-1]) for name in required)
        if end < start:
            raise RecordingError(f"{path}: in episode {number}, {' and '.join(required)} are never all "
                                 f"received at once")
        steps = _steps(end - start, target.fps)
        total += steps
        if steps > limits.MAX_EPISODE_FRAMES or total > limits.MAX_IMPORT_FRAMES:
            raise RecordingError(f"{path}: episode {number} lasts {(end - start) / 1e9:.6g} s, {steps} frames at "
                                 f"{target.fps} fps; dipa imports at most {limits.MAX_EPISODE_FRAMES} frames an "
                                 f"episode and {limits.MAX_IMPORT_FRAMES} a recording")
        grid = start + frame_time_ns(np.arange(steps), target.fps)
        if mapping.mode.presses:
            pressed = part["mode"].values.astype(bool)
            rises = part["mode"].times[pressed & ~np.r_[False, pressed[:-1]]]
            mode = np.asarray(target.cycle)[np.searchsorted(rises, grid, side="right") % len(target.cycle)]
        else:
            mode = _sample(part["mode"], grid, "hold").astype(np.int64)
        eps = (_sample(part["disturbance"], grid, mapping.disturbance.interpolation)
               if "disturbance" in part and len(part["disturbance"].times)
               else np.zeros((len(grid), len(target.action_names))))
        eps[~np.isin(mode, manual)] = 0.0
        frames = {layout.video_key(c): _held_images(messages[images[c].topic], image_times[c], grid, cameras[c],
                                                    f"{path}: episode {number}: {images[c].topic}")
                  for c in images}
        episodes.append(Episode(images=frames,
            state=_sample(part["state"], grid, mapping.state.interpolation),
            action=_sample(part["action"], grid, mapping.action.interpolation),
            disturbance=eps, mode=mode, iteration=iteration, operator_kind=mapping.operator_kind,
            operator_id=operator_id, duration_s=(end - start) / 1e9,
            success="success" in part and bool(np.any(part["success"].values.astype(bool)))))
    return episodes


def _names(cameras) -> str:
    return f"cameras {', '.join(sorted(cameras))}" if cameras else "no cameras"


def _held_images(messages: list[tuple[int, Any]], times: np.ndarray, grid: np.ndarray,
                 shape: tuple[int, int], where: str) -> np.ndarray:
    """The latest image at or before each grid time, (T, H, W, 3) uint8; black before the first."""
    index = np.searchsorted(times, grid, side="right") - 1
    frames = np.zeros((len(grid), *shape, 3), np.uint8)
    decoded: dict[int, np.ndarray] = {}
    for t, i in enumerate(index.tolist()):
        if i >= 0:
            if i not in decoded:
                decoded = {i: _decode_image(messages[i][1], shape, where)}  # images arrive in order
            frames[t] = decoded[i]
    return frames


def _decode_image(message, shape: tuple[int, int], where: str) -> np.ndarray:
    """A CompressedImage message's picture, checked to be PNG or JPEG of ``shape`` (H, W)
    before its pixels are decoded."""
    from PIL import Image, UnidentifiedImageError

    try:
        data, fmt = _get(message, "data"), _get(message, "format")
    except (KeyError, IndexError, AttributeError, TypeError, ValueError):
        raise RecordingError(f"{where}: a message has no data and format fields (a CompressedImage has both)") from None
    if isinstance(data, str):
        try:
            data = base64.b64decode(data, validate=True)
        except ValueError:
            raise RecordingError(f"{where}: an image's data is not base64") from None
    elif isinstance(data, (bytes, bytearray, memoryview)) or (isinstance(data, list) and len(data) < 1 << 26):
        data = bytes(data)
    else:
        raise RecordingError(f"{where}: an image's data is neither bytes nor base64 text")
    names = [IMAGE_FORMATS[f] for f in IMAGE_FORMATS if isinstance(fmt, str) and f in fmt.lower()]
    if not names:
        raise RecordingError(f"{where}: image format {fmt!r} is not PNG or JPEG")
    height, width = shape
    try:
        with Image.open(io.BytesIO(data), formats=names[:1]) as image:
            if image.size != (width, height):
                raise RecordingError(f"{where}: an image is {image.size[0]}×{image.size[1]}, the dataset's camera "
                                     f"is {width}×{height}")
            return np.asarray(image.convert("RGB"))
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as err:
        raise RecordingError(f"{where}: an image cannot be decoded ({str(err).splitlines()[0][:120]})") from None


def _first_image_shape(messages: list[tuple[int, Any]], where: str) -> tuple[int, int]:
    """(height, width) of a topic's first image: the size of the camera of a new dataset."""
    from PIL import Image, UnidentifiedImageError

    if not messages:
        raise RecordingError(f"{where}: no image messages")
    try:
        data = _get(messages[0][1], "data")
        data = base64.b64decode(data, validate=True) if isinstance(data, str) else bytes(data)
        with Image.open(io.BytesIO(data), formats=["PNG", "JPEG"]) as image:
            width, height = image.size
    except (KeyError, IndexError, AttributeError, TypeError, ValueError, UnidentifiedImageError, OSError):
        raise RecordingError(f"{where}: the first message is not a PNG or JPEG CompressedImage") from None
    return height, width


def import_mcap(recording: str | Path, root: str | Path, *, iteration: int, mapping: Mapping | None = None,
                spec: DatasetSpec | None = None) -> list[int]:
    """Append the recording's episodes as iteration ``iteration`` of the dataset at ``root``, in
    one commit or not at all; returns their indices.

    Without ``mapping`` the recording must be a dipa export (``dipa_export_mapping``). A missing
    dataset is created from ``spec`` (the mapping's task), or from a dipa export's metadata.
    """
    recording, root = Path(recording), Path(root)
    check_range("--iter", iteration, 1, limits.MAX_ITERATIONS)
    if root.exists() and not root.is_dir():
        raise RecordingError(f"{root} is not a folder")
    messages, metadata, used = _read(recording, lambda metadata: mapping or dipa_export_mapping(
        tuple(_exported_cameras(metadata, recording))))
    exists = root.is_dir() and any(root.iterdir())
    if exists:
        check_valid(root, frames=False)  # refuses a folder that is not a dataset, and damaged metadata
        ds = DipaDataset.open(root)
        source, named = (spec, "the mapping names") if mapping is not None else (
            (recording_spec(metadata, recording), "the recording was exported from")
            if "dipa.task" in metadata else (None, None))
        if source is not None and (ds.task_name, ds.task_config, ds.method) != (
                source.task_name, json.loads(json.dumps(source.task_config)), source.method):
            raise RecordingError(f"{root} holds task {ds.task_name} {json.dumps(ds.task_config, sort_keys=True)} "
                                 f"({ds.method}), {named} {source.task_name} "
                                 f"{json.dumps(source.task_config, sort_keys=True)} ({source.method})")
        last = max(ds.iterations, default=0)
        if iteration > last + 1:
            raise RecordingError(f"{root}'s last iteration is {last}; import as iteration {last + 1} at most")
        if ds.sigma(iteration) is None:
            raise RecordingError(f"Σ_{iteration} is not in {root}'s history; run `dipa update-disturbance "
                                 f"--iter {iteration - 1}` first, so the iteration has its disturbance level")
        target = ds.spec
        cameras = {layout.camera_of(k): ds.camera_shape(k)[:2] for k in ds.video_keys}
    else:
        if spec is None and mapping is not None:
            raise RecordingError(f"{root} does not exist and the mapping names no task to create it with "
                                 f"(add \"task\": {{\"name\": ..., \"config\": {{...}}}})")
        if iteration != 1:
            raise RecordingError(f"{root} does not exist yet; a new dataset starts at iteration 1, not {iteration}")
        target = spec or recording_spec(metadata, recording)
        problems = spec_problems(target)
        if problems:
            raise RecordingError(f"the dataset to create is not valid: {problems[0]}")
        cameras = _exported_cameras(metadata, recording) if mapping is None else {
            c: _first_image_shape(messages[s.topic], f"{recording}: {s.topic}")
            for c, s in (mapping.images or {}).items()}
    episodes = episodes_from(recording, messages, used, target, iteration, cameras)
    if exists:
        with DipaDataset.open(root, write=True) as ds:
            return ds.append_episodes(episodes)
    with new_folder(root) as staging:
        with DipaDataset.create(staging, target, cameras=cameras) as ds:
            indices = ds.append_episodes(episodes)
    return indices
