"""Clip lists and frame reading.

A clip list is CSV or JSONL with columns ``clip_id``, ``path`` (a video file, or a folder of
frames taken in sorted file-name order), ``category`` and optional ``start``/``end`` (seconds),
``source_url``, ``license``, ``fx, fy, cx, cy`` (intrinsics of the source frames, pixels),
``segmenter`` (per-clip override: ``static-background``, ``given``, ``maskrcnn`` or ``none``),
``split`` (default ``train``), ``stride`` and ``max_frames`` (sub-sampling). ``frame_index`` is
the frame's position in the source (video frame number, or index in sorted file order).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np
from PIL import Image

from acciturn_data.format import check_id

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm")


@dataclass
class Clip:
    clip_id: str
    path: str
    category: str = "car"
    split: str = "train"
    start: Optional[float] = None
    end: Optional[float] = None
    source_url: Optional[str] = None
    license: Optional[str] = None
    fx: Optional[float] = None
    fy: Optional[float] = None
    cx: Optional[float] = None
    cy: Optional[float] = None
    segmenter: Optional[str] = None
    stride: int = 1
    max_frames: Optional[int] = None
    extra: Dict[str, Any] = field(default_factory=dict)

    def K(self) -> Optional[np.ndarray]:
        if None in (self.fx, self.fy, self.cx, self.cy):
            return None
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


_FLOATS = {"start", "end", "fx", "fy", "cx", "cy"}
_INTS = {"stride", "max_frames"}


def _clip_from_row(row: Any, base: Path, where: str) -> Clip:
    if not isinstance(row, dict):
        raise ValueError(f"{where}: expected an object with clip_id, path, ..., got {type(row).__name__}")
    if None in row:
        raise ValueError(f"{where}: {len(row[None])} more cell(s) than the header has columns")
    missing = [k for k in ("clip_id", "path") if not row.get(k)]
    if missing:
        raise ValueError(f"{where}: missing {missing}")
    try:
        check_id(str(row["clip_id"]))
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    kw: Dict[str, Any] = {}
    known = set(Clip.__dataclass_fields__) - {"extra"}
    for k, v in row.items():
        if v in (None, ""):
            continue
        try:
            if k in _FLOATS:
                kw[k] = float(v)
            elif k in _INTS:
                kw[k] = int(v)
            elif k in known:
                kw[k] = str(v)
        except (TypeError, ValueError):
            kind = "a number" if k in _FLOATS else "an integer"
            raise ValueError(f"{where}: {k} must be {kind}, not {v!r}") from None
    if kw.get("stride", 1) < 1 or kw.get("max_frames", 1) < 1:
        raise ValueError(f"{where}: stride and max_frames must be at least 1")
    path = Path(kw["path"])
    kw["path"] = str(path if path.is_absolute() else (base / path))
    kw["extra"] = {k: v for k, v in row.items() if k not in known}
    return Clip(**kw)


def read_clip_list(path: "str | Path") -> List[Clip]:
    """Clips from a CSV or JSONL file; relative paths are relative to the file's folder."""
    path = Path(path)
    text = path.read_text()
    if path.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        header = reader.fieldnames or []
        repeated = sorted({h for h in header if header.count(h) > 1})
        if repeated:
            raise ValueError(f"{path}:1: header repeats column(s) {repeated}")
        rows, where = [], []
        for row in reader:
            rows.append(row)
            where.append(f"{path}:{reader.line_num}")
    else:
        rows, where = [], []
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path}:{n}: not valid JSON ({exc.msg})") from None
                where.append(f"{path}:{n}")
    clips = [_clip_from_row(r, path.parent, w) for r, w in zip(rows, where)]
    first: Dict[str, str] = {}
    for c, w in zip(clips, where):
        if c.clip_id in first:
            raise ValueError(f"{w}: duplicate clip_id {c.clip_id} (first at {first[c.clip_id]})")
        first[c.clip_id] = w
    return clips


def iter_frames(clip: Clip) -> Iterator[Tuple[int, Image.Image, str]]:
    """``(frame_index, RGB image, source name)`` for the clip's frames after sub-sampling.

    Only the selected frames are decoded to images, one at a time: for a video with
    ``max_frames``, a first decoding pass counts the frames in ``[start, end]`` on the stride and
    the second keeps the evenly spread selection, so memory does not grow with the video's length.
    """
    src = Path(clip.path)
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        picked = list(enumerate(files))[:: max(clip.stride, 1)]
        if clip.max_frames:
            picked = _even(picked, clip.max_frames)
        for i, f in picked:
            with Image.open(f) as im:
                yield i, im.convert("RGB"), f.name
        return
    if not src.is_file():
        raise FileNotFoundError(f"clip {clip.clip_id}: {src} does not exist")
    keep = None
    if clip.max_frames:  # a first pass counts the candidates, so only the selected ones are kept
        keep = set(_even_positions(sum(1 for _ in _video_candidates(clip, src)), clip.max_frames))
    for k, (n, frame) in enumerate(_video_candidates(clip, src)):
        if keep is None or k in keep:
            yield n, frame.to_image().convert("RGB"), f"frame{n:06d}"


def _video_candidates(clip: Clip, src: Path) -> Iterator[Tuple[int, Any]]:
    """Decoded frames ``(frame number, av.VideoFrame)`` inside ``[start, end]`` on the stride,
    one at a time (nothing is converted or kept here)."""
    import av

    try:
        container = av.open(str(src))
    except Exception as exc:  # PyAV raises its own error types for unreadable files
        raise ValueError(f"clip {clip.clip_id}: cannot read video {src}: {exc}") from None
    with container:
        stream = container.streams.video[0]
        rate = float(stream.average_rate or 25)
        for n, frame in enumerate(container.decode(stream)):
            t = n / rate
            if clip.start is not None and t < clip.start:
                continue
            if clip.end is not None and t > clip.end:
                break
            if n % max(clip.stride, 1) == 0:
                yield n, frame


def _even_positions(count: int, n: int) -> List[int]:
    """Positions of ``n`` evenly spread items out of ``count`` (all of them when ``count <= n``)."""
    if count <= n:
        return list(range(count))
    return [int(k) for k in np.unique(np.linspace(0, count - 1, n).round().astype(int))]


def _even(items: List, n: int) -> List:
    return [items[k] for k in _even_positions(len(items), n)]
