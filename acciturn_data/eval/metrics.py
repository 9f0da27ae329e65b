"""Pose metrics: geodesic error per image, Acc@30° (error ≤ π/6), median, bootstrap
intervals, per-azimuth breakdown, and the global calibration of a model's frame.

All errors are in degrees: ``so3.geodesic_deg(R_pred, R_gt) = ‖log(R_predᵀ R_gt)‖_F / √2``.
"""

from __future__ import annotations

from typing import Any, Dict, List, Tuple

import numpy as np

from .. import so3
from ..partition import group_positions

ACC_THRESHOLD_DEG = 30.0  # π/6


def rotation_errors_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Geodesic error per image, degrees, ``(N,)``."""
    return so3.geodesic_deg(R_pred, R_gt)


def accuracy(errors_deg: np.ndarray, threshold_deg: float = ACC_THRESHOLD_DEG) -> float:
    """Share of errors ``<= threshold_deg`` (Acc@π/6 by default), in [0, 1]."""
    errors_deg = np.asarray(errors_deg)
    return float(np.mean(errors_deg <= threshold_deg)) if errors_deg.size else float("nan")


def summarize(errors_deg: np.ndarray, bootstrap: int = 1000, seed: int = 0) -> Dict[str, Any]:
    """Acc@30°, median and mean error with 95% bootstrap intervals (percentile method)."""
    e = np.asarray(errors_deg, dtype=np.float64)
    out: Dict[str, Any] = {
        "n": int(e.size),
        "acc_at_30": accuracy(e),
        "median_deg": float(np.median(e)) if e.size else float("nan"),
        "mean_deg": float(np.mean(e)) if e.size else float("nan"),
    }
    if bootstrap and e.size:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, e.size, size=(bootstrap, e.size))
        samples = e[idx]
        acc = np.mean(samples <= ACC_THRESHOLD_DEG, axis=1)
        med = np.median(samples, axis=1)
        out["ci95"] = {
            "acc_at_30": [float(np.percentile(acc, 2.5)), float(np.percentile(acc, 97.5))],
            "median_deg": [float(np.percentile(med, 2.5)), float(np.percentile(med, 97.5))],
            "bootstrap": int(bootstrap),
            "seed": int(seed),
        }
    return out


def by_azimuth(errors_deg: np.ndarray, azimuth_deg: np.ndarray, bins: int = 12) -> List[Dict[str, Any]]:
    """Acc@30° and median per ground-truth azimuth bin over [-180°, 180°)."""
    e = np.asarray(errors_deg, dtype=np.float64)
    a = so3.wrap_deg(azimuth_deg)
    edges = np.linspace(-180.0, 180.0, bins + 1)
    which = np.clip(np.digitize(a, edges) - 1, 0, bins - 1)
    rows = []
    for b in range(bins):
        sel = e[which == b]
        rows.append({
            "azimuth_deg": [float(edges[b]), float(edges[b + 1])],
            "n": int(sel.size),
            "acc_at_30": accuracy(sel) if sel.size else None,
            "median_deg": float(np.median(sel)) if sel.size else None,
        })
    return rows


def global_alignment(R_pred: np.ndarray, R_gt: np.ndarray, refine: bool = False) -> Tuple[np.ndarray, float]:
    """The right-multiplied ``delta`` with ``R_gt ≈ R_pred @ delta`` (the paper's candidate
    search over the given images) and its mean error in degrees."""
    return so3.calibrate(R_pred, R_gt, refine=refine)


def relative_pairs(groups: np.ndarray) -> np.ndarray:
    """Positions ``(P, 2)`` of the pairs i < j within each group, in the order of
    :func:`relative_pair_errors_deg`."""
    out = []
    for sel in group_positions(np.asarray(groups)).values():
        if len(sel) > 1:
            i, j = np.triu_indices(len(sel), k=1)
            out.append(np.stack([sel[i], sel[j]], 1))
    return np.concatenate(out) if out else np.zeros((0, 2), dtype=np.int64)


def relative_pair_errors_deg(R_pred: np.ndarray, R_gt: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Errors of relative rotations ``R_i R_jᵀ`` over all pairs i < j within each group
    (clip), degrees. Invariant to any per-clip right-multiplied frame of either side."""
    out = []
    for sel in group_positions(np.asarray(groups)).values():
        if len(sel) > 1:
            out.append(so3.pairwise_relative_errors_deg(R_pred[sel], R_gt[sel]))
    return np.concatenate(out) if out else np.zeros(0)
