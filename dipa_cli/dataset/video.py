"""Camera streams as LeRobot video features: encoded with LeRobot's encoder settings
(``lerobot.configs.video``: its default AV1 or the h264 or hevc it offers) through PyAV, as its
streaming encoder does; described and decoded with LeRobot's own video utilities
(``lerobot.datasets.video_utils``).

A commit that appends episodes with camera frames writes one video file per camera holding
those episodes one after the other, as LeRobot's writer concatenates them; each episode's
rows in ``meta/episodes`` give the file and the span (``from_timestamp``/``to_timestamp``)
of its frames in it. A video file may come from another machine: it is opened only after
its size is checked, and what it decodes to is checked against the feature's shape.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from dipa_cli import limits
from dipa_cli.dataset import paths, stats
from dipa_cli.errors import DatasetError

TIMESTAMP_TOLERANCE_S = 1e-4
"""LeRobot's tolerance between a frame's timestamp and the one asked for."""


@dataclass(frozen=True)
class VideoSegment:
    """Where one episode's frames of one camera are: a video file and their span in it."""

    path: Path
    from_timestamp: float
    to_timestamp: float
    stats: dict[str, np.ndarray] = field(default_factory=dict, compare=False)
    """The episode's statistics of this camera, as ``meta/episodes`` holds them."""


def feature(height: int, width: int) -> dict:
    """A video feature of ``info.json`` before its first file (LeRobot adds ``info`` then)."""
    return {"dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"]}


def check_frame_size(width: int, height: int) -> None:
    """Frame sizes the encoder takes (yuv420p: even sides) within the scenes' offscreen buffers."""
    if not (_is_even_in(width, limits.MIN_CAMERA_SIDE, limits.MAX_CAMERA_WIDTH)
            and _is_even_in(height, limits.MIN_CAMERA_SIDE, limits.MAX_CAMERA_HEIGHT)):
        raise DatasetError(f"camera frames must be W×H with even sides, W from {limits.MIN_CAMERA_SIDE} to "
                           f"{limits.MAX_CAMERA_WIDTH} and H from {limits.MIN_CAMERA_SIDE} to "
                           f"{limits.MAX_CAMERA_HEIGHT}; got {width}×{height}")


def _is_even_in(value, low: int, high: int) -> bool:
    return type(value) is int and low <= value <= high and value % 2 == 0


CODECS = ("libsvtav1", "h264", "hevc")
"""The software encoders LeRobot's writer offers (``VideoEncoderConfig.vcodec``)."""
DEFAULT_CODEC = "libsvtav1"
"""LeRobot's default: AV1. Of the three it keeps renders closest and costs the most to encode
(at 128×128, 0.7-0.8 ms of CPU a frame against 0.15-0.2 for h264 in one thread, measured on
two loaded cores by ``benchmarks/bench_camera.py``)."""


def encoder_config(codec: str):
    """LeRobot's RGB encoder configuration for ``codec``, at its defaults for that codec
    (yuv420p, its GOP and quality)."""
    from lerobot.configs.video import RGBEncoderConfig

    if codec not in CODECS:
        raise DatasetError(f"unknown camera codec {codec!r}; one of {', '.join(CODECS)}")
    return RGBEncoderConfig(vcodec=codec)


ENCODER_THREADS = {"h264": 1, "hevc": 1}
"""LeRobot's ``encoder_threads`` for a codec. x264 and x265 write a different stream for each
number of threads, and x264 by default takes it from the cores the process may use: in one
thread a file is the same on every machine, and x264 takes less CPU time (at 128×128 about
0.2 ms a frame against 0.26-0.44 in its default threads, measured on 2 cores). SVT-AV1 writes
the same stream whatever its number of threads, and takes more CPU time in one: left at its
default."""


def encoder_settings(codec: str) -> dict:
    """``encoder_config(codec)`` as the codec, pixel format and codec options PyAV takes (with
    ``ENCODER_THREADS``)."""
    config = encoder_config(codec)
    return {"vcodec": config.vcodec, "pix_fmt": config.pix_fmt,
            "options": config.get_codec_options(ENCODER_THREADS.get(codec), as_strings=True)}


def codec_of(feature: dict) -> str | None:
    """The encoder of a video feature's files (from its ``info``; None before its first file)."""
    from lerobot.configs.video import VIDEO_CODECS_ALIASES

    info = feature.get("info")
    name = info.get("video.codec") if isinstance(info, dict) else None
    return VIDEO_CODECS_ALIASES.get(name, name) if isinstance(name, str) else None


class BackgroundEncoder:
    """Encodes blocks of (T, H, W, 3) uint8 frames, one after the other, into one video file in
    a process of its own (``dipa_cli.dataset.encoder_process``), so that encoding runs beside
    the caller; ``finish`` closes the file and gives each block's statistics; the next ``add``
    starts a new file. A process, not a thread: the codec libraries print to standard error
    (x264 its statistics once LeRobot's ``get_video_info`` has handed FFmpeg's log back to
    FFmpeg, x265 its settings), which the process sends nowhere; a crash in them
    ends the encoding, reported in one line, not the collecting process; and the encoder's and
    the statistics' hold of the interpreter's lock does not slow the loop (a rendering loop
    beside a thread encoding without pause ran at 25-65 % of its speed alone, beside a process
    at its full speed). Each block goes to the process as a raw file in ``folder`` (one write,
    so ``add`` never waits for the process), its description as a line on its standard input.

    LeRobot's streaming encoder also computes statistics of every frame, which costs more than
    the encoding; these come from LeRobot's sample of frames instead."""

    def __init__(self, fps: int, folder: Path, codec: str = DEFAULT_CODEC):
        self.fps, self.folder = fps, folder
        self._settings = encoder_settings(codec)
        self._process: subprocess.Popen | None = None
        self._path: Path | None = None
        self._blocks = 0
        self._start()  # its imports run beside the caller's first episode

    def add(self, frames: np.ndarray) -> None:
        if self._process is None:
            self._start()
        if self._path is None:
            self._path = self.folder / f"video-{id(self)}-{self._blocks}.mp4"
            self._send({"open": str(self._path), "fps": self.fps, "settings": self._settings})
        frames = np.ascontiguousarray(frames, np.uint8)
        raw = self.folder / f"block-{id(self)}-{self._blocks}.raw"
        self._blocks += 1
        frames.tofile(raw)
        self._send({"block": str(raw), "shape": list(frames.shape),
                    "sampling": stats.image_sampling(*frames.shape[:3])})

    def finish(self) -> tuple[Path, list[dict[str, np.ndarray]]]:
        """The file of the blocks added since the last ``finish``, and each block's statistics."""
        self._send({"close": True})
        reply = self._process.stdout.readline()
        path, self._path = self._path, None
        if not reply:
            code = self._process.wait()
            self._process = None
            raise DatasetError(f"video encoding failed: the encoding process ended (exit code {code})")
        outcome = json.loads(reply)
        if "error" in outcome:
            raise DatasetError(f"video encoding failed: {outcome['error']}")
        return path, [stats.from_json({"image": block})["image"] for block in outcome["stats"]]

    def close(self) -> None:
        """Ends the process (a file not finished is left unfinished)."""
        if self._process is not None:
            process, self._process = self._process, None
            with contextlib.suppress(BrokenPipeError):  # it ended already
                process.stdin.close()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            process.stdout.close()

    def __enter__(self) -> BackgroundEncoder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start(self) -> None:
        # SVT-AV1 prints its configuration on stderr unless given a log level
        environment = dict(os.environ, SVT_LOG="1")
        self._process = subprocess.Popen([sys.executable, "-m", "dipa_cli.dataset.encoder_process"],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                         env=environment, text=True)

    def _send(self, message: dict) -> None:
        try:
            self._process.stdin.write(json.dumps(message) + "\n")
            self._process.stdin.flush()
        except BrokenPipeError:
            code = self._process.wait()
            raise DatasetError(f"video encoding failed: the encoding process ended (exit code {code})") from None


def encode(frames: list[np.ndarray], fps: int, folder: Path,
           codec: str = DEFAULT_CODEC) -> tuple[Path, list[dict[str, np.ndarray]]]:
    """One video file in ``folder`` of the ``frames`` blocks one after the other, and each
    block's statistics (``BackgroundEncoder``, waited for)."""
    with BackgroundEncoder(fps, folder, codec) as encoder:
        for block in frames:
            encoder.add(block)
        return encoder.finish()


def info(path: Path) -> dict:
    """The ``info`` entry of a video feature as LeRobot records it: the stream's properties
    and the settings of the encoder of its codec (``encoder_config``)."""
    from lerobot.datasets.video_utils import get_video_info

    codec = codec_of({"info": get_video_info(path)})
    return get_video_info(path, video_encoder=encoder_config(codec))


@contextlib.contextmanager
def open_video(path: Path, where: str) -> Iterator[str]:
    """A name of the video file ``path`` opened once (``paths.open_regular``: refused when it is a
    link or not a regular file), for PyAV and LeRobot, which open files by name; refused too when
    it is larger than a video may be."""
    try:
        f = paths.open_regular(path)
    except DatasetError as err:
        raise DatasetError(f"{where}: {err}") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size > limits.MAX_VIDEO_BYTES:
            raise DatasetError(f"{where}: {path} is {size} bytes, more than the {limits.MAX_VIDEO_BYTES} "
                               f"a video file may have; refused unread")
        yield paths.fd_path(f)


def probe(path: Path, where: str) -> tuple[int, int, float]:
    """(width, height, duration in seconds) of the first video stream of ``path``, an MP4 file."""
    with open_video(path, where) as name:
        return _probe(name, path, where)


def _probe(name: str, path: Path, where: str) -> tuple[int, int, float]:
    import av

    try:
        with av.open(name) as container:
            if "mp4" not in container.format.name.split(","):  # FFmpeg opens images and raw streams too
                raise DatasetError(f"{where}: {path} is not an MP4 video (FFmpeg reads it as "
                                   f"{container.format.name})")
            if not container.streams.video or not (container.streams.video[0].width > 0
                                                   and container.streams.video[0].height > 0):
                raise DatasetError(f"{where}: {path} holds no video stream")
            stream = container.streams.video[0]
            if stream.duration is not None:
                duration = float(stream.duration * stream.time_base)
            elif container.duration is not None:
                duration = container.duration / 1_000_000
            else:
                duration = 0.0
            return int(stream.width), int(stream.height), duration
    except av.FFmpegError as err:
        raise DatasetError(f"{where}: {path} is not a readable video ({err})") from None


def decode(segment: VideoSegment, length: int, fps: int, shape: tuple[int, int, int], where: str) -> np.ndarray:
    """The ``length`` frames of ``segment`` as (T, H, W, 3) uint8, decoded with LeRobot's PyAV
    decoder at the timestamps LeRobot asks for."""
    from lerobot.datasets.video_utils import FrameTimestampError, decode_video_frames

    with open_video(segment.path, where) as name:
        width, height, _ = _probe(name, segment.path, where)
        if (height, width, 3) != tuple(shape):
            raise DatasetError(f"{where}: {segment.path} has {width}×{height} frames, the feature says "
                               f"{shape[1]}×{shape[0]}")
        timestamps = [segment.from_timestamp + i / fps for i in range(length)]
        try:
            frames = decode_video_frames(name, timestamps, TIMESTAMP_TOLERANCE_S, backend="pyav",
                                         return_uint8=True)
        except (FrameTimestampError, OSError, ValueError) as err:
            raise DatasetError(f"{where}: {segment.path} lacks frames of the episode "
                               f"({str(err).splitlines()[0]})") from None
    return frames.permute(0, 2, 3, 1).numpy()


def scratch_folder() -> tempfile.TemporaryDirectory:
    """Where files are encoded before a commit stages them (outside the dataset)."""
    return tempfile.TemporaryDirectory(prefix="dipa-video-")
