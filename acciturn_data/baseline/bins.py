"""PoseContrast-style Euler bins (numpy and torch): 15° bins, 24 azimuth / 12 elevation /
24 in-plane, with a within-bin offset δ ∈ [0, 1).

Angles in degrees: azimuth and in-plane in [-180, 180), elevation in [-90, 90]; bin ``j`` of an
angle covers ``[lo + j·15, lo + (j+1)·15)`` with ``lo = -180`` (``-90`` for elevation) and the
decoded angle is ``lo + (j + δ)·15``.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

from .. import so3

BIN_DEG = 15.0
NUM_BINS = (24, 12, 24)  # azimuth, elevation, in-plane
LOWER = (-180.0, -90.0, -180.0)


def encode(angles_deg: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` angles → bin indices ``(N, 3)`` int64 and offsets ``(N, 3)`` in [0, 1)."""
    a = np.asarray(angles_deg, dtype=np.float64).reshape(-1, 3).copy()
    a[:, 0] = so3.wrap_deg(a[:, 0])
    a[:, 2] = so3.wrap_deg(a[:, 2])
    a[:, 1] = np.clip(a[:, 1], -90.0, 90.0 - 1e-9)
    pos = (a - np.asarray(LOWER)) / BIN_DEG
    idx = np.minimum(np.floor(pos).astype(np.int64), np.asarray(NUM_BINS) - 1)
    return idx, pos - idx


def decode(idx: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode`: ``(N, 3)`` angles in degrees."""
    return np.asarray(LOWER) + (np.asarray(idx, dtype=np.float64) + np.asarray(offset, dtype=np.float64)) * BIN_DEG
