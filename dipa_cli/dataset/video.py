"""Camera streams as LeRobot video features: encoded with LeRobot's default encoder settings
(``lerobot.configs.video``) through PyAV, as its streaming encoder does; described and decoded
with LeRobot's own video utilities (``lerobot.datasets.video_utils``).

A commit that appends episodes with camera frames writes one video file per camera holding
those episodes one after the other, as LeRobot's writer concatenates them; each episode's
rows in ``meta/episodes`` give the file and the span (``from_timestamp``/``to_timestamp``)
of its frames in it. A video file may come from another machine: it is opened only after
its size is checked, and what it decodes to is checked against the feature's shape.
"""

from __future__ import annotations

import os
import queue
import stat
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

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


class BackgroundEncoder:
    """Encodes blocks of (T, H, W, 3) uint8 frames, one after the other, into one video file in
    a thread of its own, so that encoding overlaps what the caller does meanwhile (PyAV releases
    the GIL while it encodes); also computes each block's statistics
    (``stats.image_episode_stats``). ``finish`` closes the file; the next ``add`` starts a new one.

    The settings are LeRobot's default RGB encoder's (``rgb_encoder_defaults``: AV1, yuv420p,
    its GOP and quality) and the frame timing its streaming encoder uses (pts = frame number,
    time base 1/fps). That encoder itself also computes statistics of every frame in its thread,
    which costs more than the encoding; these come from LeRobot's sample of frames instead."""

    def __init__(self, fps: int, folder: Path):
        # SVT-AV1 prints its configuration on stderr unless given a log level (set here, in
        # the caller's thread: changing the environment while other threads read it is unsafe)
        os.environ.setdefault("SVT_LOG", "1")
        self.fps, self.folder = fps, folder
        self._files = 0
        self._thread: threading.Thread | None = None

    def add(self, frames: np.ndarray) -> None:
        if self._thread is None:
            self._queue: queue.Queue = queue.Queue()
            self._result: list = []
            self._path = self.folder / f"video-{id(self)}-{self._files}.mp4"
            self._files += 1
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        self._queue.put(frames)

    def finish(self) -> tuple[Path, list[dict[str, np.ndarray]]]:
        """The file of the blocks added since the last ``finish``, and each block's statistics."""
        self._queue.put(None)
        self._thread.join()
        self._thread = None
        outcome = self._result
        if outcome and isinstance(outcome[-1], BaseException):
            raise DatasetError(f"video encoding failed: {outcome[-1]}")
        return self._path, outcome

    def _run(self) -> None:
        from fractions import Fraction

        import av
        from lerobot.configs.video import rgb_encoder_defaults

        from dipa_cli.dataset.stats import image_episode_stats

        config, time_base = rgb_encoder_defaults(), Fraction(1, self.fps)
        try:
            with av.open(str(self._path), "w") as container:
                stream, pts = None, 0
                while (block := self._queue.get()) is not None:
                    if stream is None:
                        stream = container.add_stream(config.vcodec, self.fps,
                                                      options=config.get_codec_options(as_strings=True))
                        stream.pix_fmt, stream.height, stream.width = config.pix_fmt, *block.shape[1:3]
                        stream.time_base = time_base
                    for frame in block:
                        picture = av.VideoFrame.from_ndarray(frame, format="rgb24")
                        picture.pts, picture.time_base = pts, time_base
                        container.mux(stream.encode(picture))
                        pts += 1
                    self._result.append(image_episode_stats(block))
                container.mux(stream.encode())
        except Exception as err:  # reported by finish, in the caller's thread
            self._result.append(err)
            while self._queue.get() is not None:
                pass


def encode(frames: list[np.ndarray], fps: int, folder: Path) -> tuple[Path, list[dict[str, np.ndarray]]]:
    """One video file in ``folder`` of the ``frames`` blocks one after the other, and each
    block's statistics (``BackgroundEncoder``, waited for)."""
    encoder = BackgroundEncoder(fps, folder)
    for block in frames:
        encoder.add(block)
    return encoder.finish()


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
