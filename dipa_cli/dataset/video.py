"""Camera streams as LeRobot video features, encoded and decoded with LeRobot's own video
utilities (``lerobot.datasets.video_utils``, PyAV underneath).

A commit that appends episodes with camera frames writes one video file per camera holding
those episodes one after the other, as LeRobot's writer concatenates them; each episode's
rows in ``meta/episodes`` give the file and the span (``from_timestamp``/``to_timestamp``)
of its frames in it. A video file may come from another machine: it is opened only after
its size is checked, and what it decodes to is checked against the feature's shape.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from dipa_cli import limits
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


@contextlib.contextmanager
def _quiet_encoder() -> Iterator[None]:
    """SVT-AV1 prints its configuration on stderr unless told its log level."""
    before = os.environ.get("SVT_LOG")
    os.environ["SVT_LOG"] = "1"  # errors only
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("SVT_LOG", None)
        else:
            os.environ["SVT_LOG"] = before


def encode(frames: list[np.ndarray], fps: int, folder: Path) -> Path:
    """One video file in ``folder`` of the (T, H, W, 3) uint8 ``frames`` arrays one after the
    other, with LeRobot's default RGB encoder settings (``rgb_encoder_defaults``: AV1, yuv420p,
    its GOP and quality) and frame timing (pts = frame number, time base 1/fps), as LeRobot's
    streaming encoder writes them; returns its path. (That encoder also computes statistics of
    every frame in its thread, which costs more than the encoding; dipa computes them from
    LeRobot's sample of frames, ``stats.image_episode_stats``.)"""
    from fractions import Fraction

    import av
    from lerobot.configs.video import rgb_encoder_defaults

    config = rgb_encoder_defaults()
    path = folder / "camera.mp4"
    height, width = frames[0].shape[1:3]
    with _quiet_encoder():
        try:
            with av.open(str(path), "w") as container:
                stream = container.add_stream(config.vcodec, fps, options=config.get_codec_options(as_strings=True))
                stream.pix_fmt, stream.width, stream.height = config.pix_fmt, width, height
                stream.time_base = Fraction(1, fps)
                pts = 0
                for block in frames:
                    for frame in block:
                        picture = av.VideoFrame.from_ndarray(frame, format="rgb24")
                        picture.pts, picture.time_base = pts, Fraction(1, fps)
                        container.mux(stream.encode(picture))
                        pts += 1
                container.mux(stream.encode())
        except av.FFmpegError as err:
            raise DatasetError(f"video encoding failed: {err}") from None
    return path


def info(path: Path) -> dict:
    """The ``info`` entry of a video feature as LeRobot records it: the stream's properties
    and the encoder's settings."""
    from lerobot.configs.video import rgb_encoder_defaults
    from lerobot.datasets.video_utils import get_video_info

    return get_video_info(path, video_encoder=rgb_encoder_defaults())


def check_file(path: Path, where: str) -> None:
    """Refuse a video file that is a link, not a regular file, or larger than a video may be."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise DatasetError(f"{where}: {path} is missing") from None
    import stat

    if not stat.S_ISREG(st.st_mode):
        raise DatasetError(f"{where}: {path} is not a regular file")
    if st.st_size > limits.MAX_VIDEO_BYTES:
        raise DatasetError(f"{where}: {path} is {st.st_size} bytes, more than the {limits.MAX_VIDEO_BYTES} "
                           f"a video file may have; refused unread")


def probe(path: Path, where: str) -> tuple[int, int, float]:
    """(width, height, duration in seconds) of the first video stream of ``path``."""
    import av

    check_file(path, where)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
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

    width, height, _ = probe(segment.path, where)
    if (height, width, 3) != tuple(shape):
        raise DatasetError(f"{where}: {segment.path} has {width}×{height} frames, the feature says "
                           f"{shape[1]}×{shape[0]}")
    timestamps = [segment.from_timestamp + i / fps for i in range(length)]
    try:
        frames = decode_video_frames(segment.path, timestamps, TIMESTAMP_TOLERANCE_S, backend="pyav",
                                     return_uint8=True)
    except (FrameTimestampError, OSError, ValueError) as err:
        raise DatasetError(f"{where}: {segment.path} lacks frames of the episode "
                           f"({str(err).splitlines()[0]})") from None
    return frames.permute(0, 2, 3, 1).numpy()


def scratch_folder() -> tempfile.TemporaryDirectory:
    """Where files are encoded before a commit stages them (outside the dataset)."""
    return tempfile.TemporaryDirectory(prefix="dipa-video-")
