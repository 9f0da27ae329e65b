"""The stage-1 side of per-clip calibration, and the calibration errors of a release.

A calibrated release is written by :func:`builders.calibrate.calibrate_release` (a producer
step: a new version of the release); its predictions come from :func:`predict_release` here.
Everything in this module imports without torch.

``cali_err_deg`` (degrees, per clip) is the clip's noise indicator: well calibrated below 10,
typically a front/back confusion above 25; stage 2 trains on clips below 7 by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence, Tuple

import numpy as np

from .predict import predict_release

# bin edges (degrees) of the calibration-error histogram of ``acciturn info``
CALI_ERR_EDGES_DEG: Tuple[float, ...] = (0, 2, 5, 7, 10, 15, 20, 25, 30, 45, 90, 180)


@dataclass(frozen=True)
class CaliErrHistogram:
    """Calibration errors of a release's ok clips (degrees) and their counts per bin
    ``[edges[k], edges[k + 1])`` (the last bin includes 180)."""

    errors: np.ndarray
    edges: Tuple[float, ...]
    counts: np.ndarray

    def at_most(self, threshold_deg: float) -> int:
        """Clips with ``cali_err_deg <= threshold_deg``."""
        return int((self.errors <= threshold_deg).sum())


def cali_err_histogram(release: Any, edges: Sequence[float] = CALI_ERR_EDGES_DEG) -> CaliErrHistogram:
    """The :class:`CaliErrHistogram` of the ok clips of an opened calibrated release
    (:func:`acciturn_data.open_release`); clips without an error are left out."""
    videos = release.videos
    errs = np.array([e for e, s in zip(videos.column("cali_err_deg").to_pylist(), videos.column("status").to_pylist())
                     if s == "ok" and e is not None], dtype=np.float64)
    counts, _ = np.histogram(errs, bins=list(edges))
    return CaliErrHistogram(errs, tuple(edges), counts)


__all__ = ["predict_release", "cali_err_histogram", "CaliErrHistogram", "CALI_ERR_EDGES_DEG"]
