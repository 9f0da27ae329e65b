"""The object to follow in a run of still-camera frames.

Masks come from :func:`builders.segment.static_background` with a background plate that is the
per-pixel median of up to ``plate_frames`` frames spread over the run, or, with ``segmenter:
"maskrcnn"``, from :func:`builders.segment.maskrcnn` (torchvision's COCO Mask R-CNN, its instances
of ``category``; weights from ``maskrcnn_weights`` or the torch hub cache). A frame's object is the
segmenter's tracked largest component; it is kept when its area is ``min_area``-``max_area`` of
the frame and its box overlaps the previous kept box (IoU ≥ ``min_iou``). Gaps of at most
``gap_s`` seconds are bridged (the box interpolated); a longer gap ends the track. Boxes are
``(x0, y0, x1, y1)`` in analysis-frame pixels, x1/y1 exclusive.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

Box = Tuple[float, float, float, float]


@dataclass
class TrackParams:
    plate_frames: int = 41
    threshold: float = 20.0
    min_area: float = 0.004
    max_area: float = 0.6
    min_iou: float = 0.3
    gap_s: float = 0.5
    segmenter: str = "static-background"  # or "maskrcnn"
    category: str = "car"  # the COCO category Mask R-CNN follows
    maskrcnn_weights: Optional[str] = None


@dataclass
class Track:
    """Positions ``first..last`` (inclusive) of the run; ``boxes[j]`` and ``masks[j]`` for
    position ``first + j`` (a bridged frame has its interpolated box and no mask);
    ``observed[j]`` whether the frame's object was seen and overlapped the previous one."""

    first: int
    last: int
    boxes: List[Box]
    masks: List[Optional[np.ndarray]]
    observed: List[bool]

    def stability(self, a: int, b: int) -> float:
        """Share of positions ``a..b`` (run positions, inclusive) where the object was observed."""
        obs = self.observed[a - self.first:b - self.first + 1]
        return float(np.mean(obs)) if obs else 0.0


def _box(mask: np.ndarray) -> Box:
    ys, xs = np.nonzero(mask)
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def iou(a: Box, b: Box) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def track_object(frames: Sequence[np.ndarray], fps: float, params: Optional[TrackParams] = None) -> List[Track]:
    """Tracks of the largest moving object in ``frames`` (uint8 RGB of one still-camera run, at
    ``fps`` frames per second), in order; empty when nothing moves."""
    from PIL import Image

    from ..segment import maskrcnn, static_background

    p = params or TrackParams()
    if len(frames) < 3:
        return []
    if p.segmenter == "maskrcnn":
        masks = maskrcnn([Image.fromarray(f) for f in frames], p.category, p.maskrcnn_weights)
    elif p.segmenter == "static-background":
        pick = np.unique(np.linspace(0, len(frames) - 1, min(p.plate_frames, len(frames))).round().astype(int))
        plate = np.median(np.stack([frames[i] for i in pick]), axis=0).astype(np.uint8)
        masks = static_background(frames, background=Image.fromarray(plate), threshold=p.threshold)  # type: ignore[arg-type]
    else:
        raise ValueError(f"clips find: segmenter {p.segmenter!r}: use static-background or maskrcnn")
    area = frames[0].shape[0] * frames[0].shape[1]
    gap = max(1, int(round(p.gap_s * fps)))
    tracks: List[Track] = []
    cur: Optional[Track] = None
    missing = 0
    for i, m in enumerate(masks):
        box = None
        if m is not None and p.min_area <= m.sum() / area <= p.max_area:
            box = _box(m)
            if cur is not None and iou(box, cur.boxes[-1]) < p.min_iou:
                if missing >= gap:  # another object: the track ends here
                    tracks.append(cur)
                    cur, missing = None, 0
                else:
                    box = None
        if box is not None:
            if cur is not None and missing and missing <= gap:
                last = cur.boxes[-1]
                for g in range(1, missing + 1):  # bridge the gap
                    w = g / (missing + 1)
                    cur.boxes.append(tuple(float(x) for x in (1 - w) * np.array(last) + w * np.array(box)))  # type: ignore[arg-type]
                    cur.masks.append(None)
                    cur.observed.append(False)
            elif cur is not None and missing:
                tracks.append(cur)
                cur = None
            if cur is None:
                cur = Track(i, i, [], [], [])
            cur.boxes.append(box)
            cur.masks.append(m)
            cur.observed.append(True)
            cur.last = i
            missing = 0
        elif cur is not None:
            missing += 1
            if missing > gap:
                tracks.append(cur)
                cur, missing = None, 0
    if cur is not None:
        tracks.append(cur)
    return [t for t in tracks if t.last - t.first >= 2]
