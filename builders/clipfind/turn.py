"""How much the tracked object turns: rotations over windows of ``step_s`` seconds.

For each window of frames ``i..i+step`` (``step = round(step_s · fps)``; a window starts
every ``window_every`` frames), corners are found inside the object's mask in frame ``i`` (on
the crop around the window's boxes with ``margin``, scaled so its longer side is ``crop_side``
pixels) and followed through the window with
pyramidal Lucas-Kanade (kept when the backward track returns within ``fb_px`` pixels). The
points' tracks are factorised under scaled orthography (Tomasi-Kanade, with the metric
upgrade), which suits an object that is small in the frame where a two-view essential matrix
confuses turning with moving sideways; the angle (degrees) of the rotation between the window's
first and last frames is the window's turn. A window whose points keep their shape (root mean
square change of the centred points below ``still_px`` crop pixels) does not turn, and one with
fewer than ``min_points`` tracked points is not measured.

The per-frame turn rate (degrees per second) is the mean rate of the windows holding the frame;
a stretch of frames at ``min_rate`` or more is trimmed at both ends to where the rate reaches
half its median, so a segment ends within about a frame of where the object stops turning
rather than half a window later.

A turning segment is a stretch of tracked frames whose rate is at least ``min_rate`` deg/s
(gaps of at most ``gap_s`` seconds bridged), lasting at least ``min_length_s`` seconds, in
which the summed turn reaches ``min_turn_deg``. The paper's instances turn at least 180°; on the
synthetic long videos the estimate is 0.76-1.02 of the true turn (short where a flat,
camera-facing side turns), so the default asks 150°.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

from .track import Box, Track


@dataclass
class TurnParams:
    step_s: float = 0.6
    crop_side: int = 192
    margin: float = 0.15
    max_points: int = 120
    window_every: int = 2
    fb_px: float = 0.7
    min_points: int = 8
    still_px: float = 1.0
    min_rate: float = 20.0
    gap_s: float = 0.5
    min_length_s: float = 2.0
    min_turn_deg: float = 150.0


def _window_crops(frames: Sequence[np.ndarray], boxes: Sequence[Box], mask: Optional[np.ndarray],
                  p: TurnParams) -> Tuple[List[np.ndarray], Optional[np.ndarray]]:
    import cv2

    H, W = frames[0].shape[:2]
    b = np.asarray(boxes, dtype=np.float64)
    x0, y0 = b[:, :2].min(0)
    x1, y1 = b[:, 2:].max(0)
    m = p.margin * max(x1 - x0, y1 - y0)
    X0, Y0, X1, Y1 = int(max(0, x0 - m)), int(max(0, y0 - m)), int(min(W, x1 + m)), int(min(H, y1 + m))
    if X1 - X0 < 8 or Y1 - Y0 < 8:
        return [], None
    s = p.crop_side / max(X1 - X0, Y1 - Y0)
    size = (max(8, int(round((X1 - X0) * s))), max(8, int(round((Y1 - Y0) * s))))
    crops = [cv2.resize(cv2.cvtColor(f[Y0:Y1, X0:X1], cv2.COLOR_RGB2GRAY), size, interpolation=cv2.INTER_LINEAR)
             for f in frames]
    m0 = None
    if mask is not None:
        m0 = cv2.resize(mask[Y0:Y1, X0:X1].astype(np.uint8) * 255, size, interpolation=cv2.INTER_NEAREST)
    return crops, m0


def point_tracks(crops: Sequence[np.ndarray], mask: Optional[np.ndarray], p: TurnParams) -> np.ndarray:
    """Corner tracks ``(frames, points, 2)`` (crop pixels) through ``crops``, forward-backward checked."""
    import cv2

    p0 = cv2.goodFeaturesToTrack(crops[0], p.max_points, 0.01, 3, mask=mask)
    if p0 is None:
        return np.zeros((len(crops), 0, 2), np.float32)
    pts, alive, cur = [p0.reshape(-1, 2)], np.ones(len(p0), bool), p0
    lk = dict(winSize=(15, 15), maxLevel=3)
    for a, b in zip(crops[:-1], crops[1:]):
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(a, b, cur, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, nxt, None, **lk)
        fb = np.linalg.norm((back - cur).reshape(-1, 2), axis=1)
        alive &= (st.ravel() == 1) & (st2.ravel() == 1) & (fb < p.fb_px)
        pts.append(nxt.reshape(-1, 2))
        cur = nxt
    return np.stack(pts)[:, alive]


def _sym_row(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Coefficients of ``a^T L b`` in the six entries of a symmetric ``L``."""
    return np.array([a[0] * b[0], a[0] * b[1] + a[1] * b[0], a[0] * b[2] + a[2] * b[0], a[1] * b[1],
                     a[1] * b[2] + a[2] * b[1], a[2] * b[2]])


def factorised_angle(tracks: np.ndarray) -> float:
    """Rotation angle (degrees) between the first and last frames of point ``tracks``
    ``(frames, points, 2)`` under scaled orthography (Tomasi-Kanade factorisation and metric
    upgrade)."""
    F = tracks.shape[0]
    keep = np.ones(tracks.shape[1], bool)
    for _ in range(2):  # fit, drop the points the rank-3 model explains worst, refit
        t = tracks[:, keep]
        c = t - t.mean(1, keepdims=True)
        W = np.stack([c[:, :, 0], c[:, :, 1]], 1).reshape(2 * F, -1).astype(np.float64)
        U, S, Vt = np.linalg.svd(W, full_matrices=False)
        resid = np.linalg.norm(W - (U[:, :3] * S[:3]) @ Vt[:3], axis=0)
        bad = resid > 3 * max(float(np.median(resid)), 0.05)
        if not bad.any() or keep.sum() - bad.sum() < 6:
            break
        keep[np.flatnonzero(keep)[bad]] = False
    M = U[:, :3] * np.sqrt(S[:3])
    A, y = [], []
    for f in range(F):
        a, b = M[2 * f], M[2 * f + 1]
        A += [_sym_row(a, a) - _sym_row(b, b), _sym_row(a, b)]
        y += [0.0, 0.0]
    A.append(_sym_row(M[0], M[0]))
    y.append(1.0)
    q = np.linalg.lstsq(np.array(A), np.array(y), rcond=None)[0]
    L = np.array([[q[0], q[1], q[2]], [q[1], q[3], q[4]], [q[2], q[4], q[5]]])
    w, V = np.linalg.eigh(L)
    w = np.maximum(w, 1e-6 * max(w.max(), 1e-12))
    Q = V @ np.diag(np.sqrt(w))
    Rs = []
    for f in (0, F - 1):
        a, b = M[2 * f] @ Q, M[2 * f + 1] @ Q
        u, _, vt = np.linalg.svd(np.stack([a, b, np.cross(a, b)]))
        Rs.append(u @ vt)
    R = Rs[1] @ Rs[0].T
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def window_angle(frames: Sequence[np.ndarray], boxes: Sequence[Box], mask: Optional[np.ndarray],
                 p: TurnParams) -> Optional[float]:
    """The object's turn (degrees) from the first to the last of ``frames`` (analysis frames
    with the object's boxes; ``mask``: the first frame's object mask), or None when too few
    points could be followed (see the module docstring)."""
    crops, m0 = _window_crops(frames, boxes, mask, p)
    if not crops:
        return None
    tr = point_tracks(crops, m0, p)
    if tr.shape[1] < p.min_points:
        return None
    c = tr - tr.mean(1, keepdims=True)
    if float(np.sqrt(((c[-1] - c[0]) ** 2).sum(1).mean())) < p.still_px:
        return 0.0
    return factorised_angle(tr)


def turn_rates(angles: Sequence[Tuple[int, int, float]], n: int, times: Sequence[float]) -> np.ndarray:
    """Per-frame turn rates (deg/s) for ``n`` frames from window angles ``(i, j, deg)``
    between frames ``i < j`` at ``times`` (seconds): the mean rate of the windows that hold the
    frame and the next one (NaN where no window does)."""
    t = np.asarray(times, dtype=np.float64)
    total, count = np.zeros(n), np.zeros(n)
    for i, j, deg in angles:
        total[i:j] += deg / max(t[j] - t[i], 1e-6)
        count[i:j] += 1
    rate = np.full(n, np.nan)
    rate[count > 0] = total[count > 0] / count[count > 0]
    if n > 1 and count[n - 2] > 0:
        rate[n - 1] = rate[n - 2]
    return rate


def track_rates(track: Track, frames: Sequence[np.ndarray], times: Sequence[float], fps: float,
                p: Optional[TurnParams] = None) -> np.ndarray:
    """Turn rate (deg/s) at each position of ``track`` (NaN where no window measured it), from
    the windows over the run's ``frames`` at ``times`` (seconds)."""
    p = p or TurnParams()
    step = max(2, int(round(p.step_s * fps)))
    n = track.last - track.first + 1
    angles = []
    for i in range(0, n - 1, p.window_every):
        j = min(i + step, n - 1)
        if j - i < max(2, step // 2) or (i > 0 and j - i < step):
            break
        mask = track.masks[i]
        if mask is None:
            continue
        a = window_angle(frames[track.first + i:track.first + j + 1], track.boxes[i:j + 1], mask, p)
        if a is not None:
            angles.append((i, j, a))
    return turn_rates(angles, n, [times[track.first + j] for j in range(n)])


def rate_segments(ts: Sequence[float], rate: Sequence[float], observed: Sequence[bool],
                  p: Optional[TurnParams] = None) -> List[dict]:
    """Turning segments of a rate series (``rate[q]`` deg/s at time ``ts[q]`` seconds, NaN where
    the object was not followed or not measured): dicts with positions ``first``/``last``,
    ``turn_deg``, ``rate_deg_s`` (median) and ``stability`` (share of ``observed`` positions)."""
    p = p or TurnParams()
    rate = np.asarray(rate, dtype=np.float64)
    on = np.nan_to_num(rate) >= p.min_rate
    idx = np.flatnonzero(on)
    for a, b in zip(idx[:-1], idx[1:]):  # bridge gaps of at most gap_s seconds
        if b - a > 1 and ts[b] - ts[a] <= p.gap_s + 1e-6:
            on[a:b] = True
    for q, r in _stretches(on):  # trim each stretch to where the rate is at least half its median (half maximum)
        half = 0.5 * float(np.nanmedian(rate[q:r + 1]))
        a, b = q, r
        while a < b and not np.nan_to_num(rate[a]) >= half:
            on[a] = False
            a += 1
        while b > a and not np.nan_to_num(rate[b]) >= half:
            on[b] = False
            b -= 1
    rate = np.nan_to_num(rate)
    out = []
    for q, r in _stretches(on):
        turn = float((rate[q:r] * np.diff(np.asarray(ts[q:r + 1], dtype=np.float64))).sum())
        if ts[r] - ts[q] >= p.min_length_s and turn >= p.min_turn_deg:
            out.append({"first": q, "last": r, "turn_deg": turn, "rate_deg_s": float(np.median(rate[q:r + 1])),
                        "stability": float(np.mean(np.asarray(observed[q:r + 1], dtype=bool)))})
    return out


def _stretches(on: np.ndarray) -> List[Tuple[int, int]]:
    """``(first, last)`` positions of every run of True in ``on``."""
    runs, q, n = [], 0, len(on)
    while q < n:
        if not on[q]:
            q += 1
            continue
        r = q
        while r + 1 < n and on[r + 1]:
            r += 1
        runs.append((q, r))
        q = r + 1
    return runs


def turning_segments(track: Track, frames: Sequence[np.ndarray], times: Sequence[float], fps: float,
                     p: Optional[TurnParams] = None) -> List[dict]:
    """Turning segments of ``track`` (see :func:`rate_segments`), ``first``/``last`` as
    positions in the run whose ``frames`` and ``times`` (seconds) are given."""
    rate = track_rates(track, frames, times, fps, p)
    ts = [times[track.first + j] for j in range(len(rate))]
    out = rate_segments(ts, rate, track.observed, p)
    for s in out:
        s["first"] += track.first
        s["last"] += track.first
    return out
