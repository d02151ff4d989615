"""The process a ``video.BackgroundEncoder`` encodes in. It reads JSON lines on standard input:

- ``{"open": PATH, "fps": N, "settings": {...}}`` starts a video file (``VideoFile``; the
  settings are ``video.encoder_settings``'s);
- ``{"block": RAW, "shape": [T, H, W, 3], "sampling": [INDICES, STEP]}`` encodes the frames of
  the raw file ``RAW`` (deleted once read) and computes their statistics;
- ``{"close": true}`` ends the file and answers one line on standard output: the blocks'
  statistics, ``{"stats": [...]}``, or the first error, ``{"error": "..."}``.

It ends when its standard input does. What the codec libraries print goes to standard error,
never into the answers.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from fractions import Fraction

import av
import numpy as np

from dipa_cli.dataset.stats import sampled_image_stats, to_json


class VideoFile:
    """A video file being written: blocks of (T, H, W, 3) uint8 frames one after the other,
    timed as LeRobot's streaming encoder times them (pts = frame number, time base 1/fps),
    each block's statistics computed over the sample ``stats.image_sampling`` gives."""

    def __init__(self, path: str, fps: int, settings: dict):
        self.settings, self._fps, self._time_base = settings, fps, Fraction(1, fps)
        self._container = av.open(path, "w")
        self._stream, self._pts = None, 0

    def write(self, frames: np.ndarray, sampling: tuple[list[int], int]) -> dict[str, np.ndarray]:
        if self._stream is None:
            self._stream = self._container.add_stream(self.settings["vcodec"], self._fps,
                                                      options=self.settings["options"])
            self._stream.pix_fmt, self._stream.height, self._stream.width = self.settings["pix_fmt"], *frames.shape[1:3]
            self._stream.time_base = self._time_base
        for frame in frames:
            picture = av.VideoFrame.from_ndarray(frame, format="rgb24")
            picture.pts, picture.time_base = self._pts, self._time_base
            self._container.mux(self._stream.encode(picture))
            self._pts += 1
        return sampled_image_stats(frames, *sampling)

    def close(self) -> None:
        try:
            if self._stream is not None:
                self._container.mux(self._stream.encode())
        finally:
            self._container.close()


def main() -> None:
    answers = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    video_file, block_stats, failure = None, [], None
    for line in sys.stdin:
        message = json.loads(line)
        if "close" in message:
            try:
                if video_file is not None:
                    video_file.close()
            except Exception as err:
                failure = failure or err
            answer = ({"error": str(failure) or type(failure).__name__} if failure
                      else {"stats": [to_json({"image": s})["image"] for s in block_stats]})
            answers.write(json.dumps(answer) + "\n")
            answers.flush()
            video_file, block_stats, failure = None, [], None
            continue
        if failure is not None:  # the file is lost; what follows until its close is skipped
            if "block" in message:
                with contextlib.suppress(OSError):
                    os.unlink(message["block"])
            continue
        try:
            if "open" in message:
                video_file = VideoFile(message["open"], message["fps"], message["settings"])
            else:
                frames = _read_block(message["block"], message["shape"])
                indices, step = message["sampling"]
                block_stats.append(video_file.write(frames, (indices, step)))
        except Exception as err:
            failure = err


def _read_block(path: str, shape: list[int]) -> np.ndarray:
    try:
        frames = np.fromfile(path, np.uint8)
    finally:
        os.unlink(path)
    return frames.reshape(shape)


if __name__ == "__main__":
    main()
