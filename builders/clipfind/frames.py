"""Streaming decode of a video into analysis frames (PyAV), one at a time.

An analysis frame is a decoded frame kept at about ``fps`` frames per second (every
``round(rate / fps)``-th source frame), scaled down so that its longer side is at most
``max_side`` pixels (aspect kept, even sizes). ``index`` is the frame's number in the source (as
``frame_index`` in a clip list) and ``t = index / rate`` its time in seconds, the convention of
:mod:`builders.clips` (a clip's ``start``/``end`` select the frames with ``start <= t <= end``).
``scale`` maps source pixels to analysis pixels (``x_analysis = scale * x_source``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np


class VideoError(ValueError):
    """A video that cannot be read, or is truncated; the message is one line naming the file."""


@dataclass
class VideoInfo:
    """``rate``: frames per second of the source; ``frames``: the container's frame count (0
    when unknown); ``duration_s``: its duration (seconds, 0 when unknown); ``width``/``height``:
    source size in pixels."""

    path: str
    rate: float
    frames: int
    duration_s: float
    width: int
    height: int


@dataclass
class AnalysisFrame:
    index: int
    t: float
    rgb: np.ndarray  # uint8 (h, w, 3), analysis resolution
    scale: float


def probe(path: "str | Path") -> VideoInfo:
    """The video's frame rate, frame count, duration and size, without decoding; a file PyAV
    cannot open, or one without a video stream, raises :class:`VideoError`."""
    import av

    path = str(path)
    if not Path(path).is_file():
        raise VideoError(f"{path}: no such file")
    try:
        with av.open(path) as c:
            if not c.streams.video:
                raise VideoError(f"{path}: holds no video stream")
            s = c.streams.video[0]
            rate = float(s.average_rate or s.guessed_rate or 0) or 25.0
            duration = float(s.duration * s.time_base) if s.duration and s.time_base else (
                c.duration / 1e6 if c.duration else 0.0)
            return VideoInfo(path, rate, int(s.frames or 0), duration, int(s.codec_context.width or 0),
                             int(s.codec_context.height or 0))
    except VideoError:
        raise
    except Exception as exc:  # PyAV raises its own error types for unreadable files
        raise VideoError(f"{path}: cannot read video ({_first_line(exc, path)})") from None


def _first_line(exc: BaseException, path: str = "") -> str:
    text = str(exc).strip().splitlines()
    line = text[0] if text else ""
    if path:  # PyAV repeats the file name at the end
        line = line.replace(f": '{path}'", "").replace(f": {path}", "")
    return f"{type(exc).__name__}: {line}" if line else type(exc).__name__


def analysis_frames(path: "str | Path", fps: float = 10.0, max_side: int = 256,
                    info: Optional[VideoInfo] = None) -> Iterator[AnalysisFrame]:
    """Analysis frames of ``path`` in order, decoded one at a time (see the module docstring).

    A decoding error part-way, or a video that ends before the frame count or duration its
    container announces (by more than 2% and 2 frames), raises :class:`VideoError` ("truncated")
    after the frames read so far were yielded."""
    import av

    info = info or probe(path)
    step = max(1, int(round(info.rate / fps)))
    scale = min(1.0, max_side / max(info.width, info.height, 1))
    w = max(2, int(round(info.width * scale / 2)) * 2)
    h = max(2, int(round(info.height * scale / 2)) * 2)
    n = -1
    try:
        with av.open(str(path)) as c:
            stream = c.streams.video[0]
            stream.thread_type = "AUTO"
            for n, frame in enumerate(c.decode(stream)):
                if n % step == 0:
                    rgb = frame.reformat(width=w, height=h, format="rgb24").to_ndarray()
                    yield AnalysisFrame(n, n / info.rate, rgb, w / max(info.width, 1))
    except VideoError:
        raise
    except Exception as exc:
        raise VideoError(f"{path}: truncated or corrupt after frame {n + 1} ({(n + 1) / info.rate:.2f} s): "
                         f"{_first_line(exc, str(path))}") from None
    decoded = n + 1
    expected = info.frames or int(round(info.duration_s * info.rate))
    if expected and decoded < expected - max(2, 0.02 * expected):
        raise VideoError(f"{path}: truncated: {decoded} frames decoded ({decoded / info.rate:.2f} s) of the "
                         f"{expected} its container announces")
    if decoded == 0:
        raise VideoError(f"{path}: no frame could be decoded")
