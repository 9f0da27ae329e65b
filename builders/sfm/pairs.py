"""Which image pairs the exhaustive fallback matches.

Matching costs about the same for every pair, whether or not the two views overlap, and the
fallback's pairs grow with the square of the clip: most of a ring's far pairs share nothing
(templeRing: 117 of the 666 pairs more than ``overlap`` frames apart verify). Before matching a
pair in full, its two views' largest-scale SIFT features (the ones a change of view keeps) are
compared: a pair whose samples hold too few mutual nearest neighbours passing the ratio test
is not matched. Each image keeps its best-agreeing pairs whatever their count, so no image is
left out by the screen. This is the role hloc gives image retrieval, with descriptors the
database already holds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

from .database import open_database
from .job import SfmOptions

# Lowe's ratio on descriptor distances: a sample feature agrees with its nearest neighbour in
# the other sample when that one is clearly closer than the second nearest
SAMPLE_RATIO = 0.8


def feature_sample(keypoints: np.ndarray, descriptors: np.ndarray, size: int) -> np.ndarray:
    """The unit-length descriptors ``(min(size, N), D)`` of the ``size`` largest-scale keypoints.
    ``keypoints`` ``(N, 6)``: COLMAP's ``x, y, a11, a12, a21, a22`` (the scale is the affine
    shape's determinant) or ``(N, 4)``: ``x, y, scale, orientation``."""
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.shape[1] >= 6:
        scale = np.abs(kp[:, 2] * kp[:, 5] - kp[:, 3] * kp[:, 4])
    else:
        scale = kp[:, 2]
    x = np.asarray(descriptors, dtype=np.float32)[np.argsort(-scale, kind="stable")[:size]]
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-9)


def agreeing_features(x: np.ndarray, y: np.ndarray, ratio: float = SAMPLE_RATIO) -> int:
    """How many rows of ``x`` and ``y`` (unit descriptors) are each other's nearest neighbour
    and pass the ratio test against the second nearest in ``y``."""
    if len(x) < 1 or len(y) < 2:
        return 0
    sim = x @ y.T
    nearest, back = sim.argmax(axis=1), sim.argmax(axis=0)
    rows = np.arange(len(x))
    best = sim[rows, nearest].copy()
    sim[rows, nearest] = -1.0
    second = sim.max(axis=1)
    # unit vectors: squared distance 2 - 2 cos
    passes = (2.0 - 2.0 * best) < ratio ** 2 * (2.0 - 2.0 * second)
    return int(((back[nearest] == rows) & passes).sum())


def likely_pairs(db_path: Path, pairs: Sequence[Tuple[str, str]], opts: SfmOptions) -> List[Tuple[str, str]]:
    """The name ``pairs`` worth matching in full: those whose samples of
    ``opts.pair_screen_features`` features agree on at least ``opts.pair_screen_min_agreeing``,
    and each image's ``opts.pair_screen_keep_per_image`` best-agreeing pairs. All of ``pairs``
    when the screen is off (``pair_screen_features`` 0)."""
    pairs = list(pairs)
    if opts.pair_screen_features <= 0 or not pairs:
        return pairs
    names = sorted({n for pair in pairs for n in pair})
    with open_database(db_path) as db:
        by_name = {image.name: image.image_id for image in db.read_all_images()}
        samples: Dict[str, np.ndarray] = {}
        for name in names:
            image_id = by_name[name]
            keypoints = np.asarray(db.read_keypoints(image_id))
            descriptors = np.asarray(db.read_descriptors(image_id).data)
            samples[name] = feature_sample(keypoints, descriptors, opts.pair_screen_features)
    scores = np.array([agreeing_features(samples[a], samples[b]) for a, b in pairs])
    keep = scores >= opts.pair_screen_min_agreeing
    for name in names:
        mine = np.flatnonzero([name in pair for pair in pairs])
        keep[mine[np.argsort(-scores[mine], kind="stable")[:opts.pair_screen_keep_per_image]]] = True
    return [pair for pair, k in zip(pairs, keep) if k]
