"""Shot boundaries and camera stillness from frame statistics, online over a short window.

On grey thumbnails (``thumb_width`` pixels wide, values 0-255) of consecutive analysis frames:

* **hard cut** before frame ``i``: the mean absolute difference to frame ``i - 1`` is at least
  ``cut_min`` grey levels and ``cut_ratio`` times the median of the shot's last eight
  differences;
* **blend** (cross-fade, fade to or from black) at frame ``i``: frame ``i`` is a mix
  ``(1 - a) · F[i-k] + a · F[i+k]`` of the frames ``k`` before and after it (residual below
  ``mix_residual`` of the change, ``0.08 < a < 0.92``) while they differ by at least
  ``mix_min_change`` grey levels on average;
* **camera motion** at frame ``i``: phase correlation of ``F[i-k]`` and ``F[i+k]`` finds a shift
  of more than ``shift_px`` thumbnail pixels that explains the change (shifting ``F[i-k]`` by it
  leaves less than ``shift_gain`` of the difference): a pan or a shake.

Blended and moving frames, widened by ``k`` frames on each side, are *unstable*; the stable
stretches between cuts and unstable frames are the runs in which objects are looked for (a
still camera is what static-background segmentation needs). Decisions come ``2k`` frames late,
so the detector holds ``2k + 1`` thumbnails.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Deque, Iterator, List, Optional, Tuple

import numpy as np


@dataclass
class ShotParams:
    thumb_width: int = 64
    cut_min: float = 14.0
    cut_ratio: float = 4.0
    k: int = 3
    mix_residual: float = 0.3
    mix_min_change: float = 3.0
    shift_px: float = 0.6
    shift_gain: float = 0.6


def thumbnail(rgb: np.ndarray, width: int) -> np.ndarray:
    """Grey float32 thumbnail ``width`` pixels wide (aspect kept)."""
    import cv2

    h = max(8, int(round(rgb.shape[0] * width / rgb.shape[1])))
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, (width, h), interpolation=cv2.INTER_AREA).astype(np.float32)


def blend_score(a: np.ndarray, c: np.ndarray, b: np.ndarray) -> Tuple[float, float, float]:
    """``(residual share, mix weight, mean change)`` of frame ``c`` as a mix of ``a`` and ``b``."""
    d = b - a
    dd = float((d * d).sum())
    change = float(np.abs(d).mean())
    if dd <= 1e-6:
        return 1.0, 0.0, change
    alpha = float(((c - a) * d).sum() / dd)
    resid = float(np.linalg.norm(c - a - alpha * d) / np.sqrt(dd))
    return resid, alpha, change


def camera_shift(a: np.ndarray, b: np.ndarray) -> Tuple[float, float]:
    """``(shift, gain)``: the length of the translation (thumbnail pixels) that phase
    correlation finds from ``a`` to ``b``, and the mean absolute difference after shifting
    ``a`` by it as a share of the difference before (inside the overlap). A camera that moves
    gives a clear shift with a gain well below 1; an object moving in front of a still
    background gives no gain (shifting the background makes it worse)."""
    import cv2

    win = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
    (dx, dy), _ = cv2.phaseCorrelate(a, b, win)
    shift = float(np.hypot(dx, dy))
    if shift < 0.25 or abs(dx) > a.shape[1] / 3 or abs(dy) > a.shape[0] / 3:
        return shift, 1.0
    moved = cv2.warpAffine(a, np.float32([[1, 0, dx], [0, 1, dy]]), (a.shape[1], a.shape[0]))
    bx, by = int(np.ceil(abs(dx))) + 1, int(np.ceil(abs(dy))) + 1
    inner = (slice(by, a.shape[0] - by), slice(bx, a.shape[1] - bx))
    before = float(np.abs(b[inner] - a[inner]).mean())
    after = float(np.abs(b[inner] - moved[inner]).mean())
    return shift, (after / before if before > 1e-6 else 1.0)


class ShotDetector:
    """Feed analysis frames with :meth:`push`, then :meth:`finish`; both yield events:
    ``("cut", None, None)`` before the first frame of a new shot, and ``("frame", item, stable)``
    for every fed item in order (``item`` is what was pushed)."""

    def __init__(self, params: Optional[ShotParams] = None) -> None:
        self.p = params or ShotParams()
        self.items: List[Any] = []  # the current shot's pending items
        self.thumbs: List[np.ndarray] = []
        self.raw: List[Optional[bool]] = []  # unstable before widening, None = not yet known
        self.diffs: Deque[float] = deque(maxlen=8)
        self.prev: Optional[np.ndarray] = None
        self.offset = 0  # shot position of items[0]
        self.emitted_raw: Deque[bool] = deque(maxlen=self.p.k)  # raw flags of the last emitted frames
        self.cuts = 0
        self.unstable_frames = 0

    def _raw_flag(self, i: int, a: int, b: int) -> bool:
        """Unstable flag of pending frame ``i`` with neighbours ``a``, ``b`` (pending positions)."""
        if a == i or b == i:
            return False
        A, C, B = self.thumbs[a], self.thumbs[i], self.thumbs[b]
        resid, alpha, change = blend_score(A, C, B)
        if change >= self.p.mix_min_change and resid < self.p.mix_residual and 0.08 < alpha < 0.92:
            return True
        shift, gain = camera_shift(A, B)
        return shift > self.p.shift_px and gain < self.p.shift_gain

    def push(self, item: Any, rgb: np.ndarray) -> Iterator[Tuple[str, Any, Optional[bool]]]:
        th = thumbnail(rgb, self.p.thumb_width)
        if self.prev is not None and th.shape == self.prev.shape:
            d = float(np.abs(th - self.prev).mean())
            base = float(np.median(self.diffs)) if self.diffs else 0.0
            if d >= self.p.cut_min and d >= self.p.cut_ratio * max(base, 1.0):
                yield from self.finish()
                self.cuts += 1
                yield ("cut", None, None)
            else:
                self.diffs.append(d)
        elif self.prev is not None:
            yield from self.finish()
            yield ("cut", None, None)
        self.prev = th
        self.items.append(item)
        self.thumbs.append(th)
        self.raw.append(None)
        k = self.p.k
        j = len(self.items) - 1
        i = j - k
        if i >= 0:
            kk = min(k, i)  # frames before a cut are not compared with frames after it
            self.raw[i] = self._raw_flag(i, i - kk, i + kk)
        yield from self._emit(final=False)

    def _emit(self, final: bool) -> Iterator[Tuple[str, Any, Optional[bool]]]:
        k = self.p.k
        while self.items:
            window = self.raw[:k + 1]
            if not final and (len(window) < k + 1 or any(r is None for r in window)):
                return
            flags = list(self.emitted_raw) + [bool(r) for r in window]
            stable = not any(flags)
            self.unstable_frames += not stable
            self.emitted_raw.append(bool(self.raw[0]))
            item = self.items.pop(0)
            self.thumbs.pop(0)
            self.raw.pop(0)
            self.offset += 1
            yield ("frame", item, stable)

    def finish(self) -> Iterator[Tuple[str, Any, Optional[bool]]]:
        """Flush the shot in progress (at a cut or at the end of the video)."""
        k = self.p.k
        n = len(self.items)
        for i in range(n):
            if self.raw[i] is None:
                kk = min(k, i, n - 1 - i)
                self.raw[i] = self._raw_flag(i, i - kk, i + kk)
        yield from self._emit(final=True)
        self.diffs.clear()
        self.emitted_raw.clear()
        self.offset = 0
