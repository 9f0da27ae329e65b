"""Geometric quality checks of a clip's SfM rotations (a full registration count can hide
wrong poses).

* registered share ≥ ``min_registered_share``;
* mean reprojection error ≤ ``max_reproj_error_px``;
* rotation steps between consecutive registered frames agree with their neighbours: the share
  of steps differing from the median of the 11-step window around them by more than ``max(step_abs_tol_deg,
  step_rel_tol · median)`` must stay ≤ ``max_step_outlier_share``;
* no step between consecutive frames exceeds ``max(max_jump_deg, max_jump_ratio · median)``
  (a jump is the signature of a front/rear flip);
* for turning clips (median step ≥ 0.5°), the rotation axes of consecutive steps agree: the mean
  resultant length of the sign-aligned unit axes ≥ ``min_axis_consistency``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from acciturn_data import so3


@dataclass
class QAOptions:
    min_registered_share: float = 0.8
    max_reproj_error_px: float = 2.0
    step_abs_tol_deg: float = 2.0
    step_rel_tol: float = 0.5
    max_step_outlier_share: float = 0.15
    min_axis_consistency: float = 0.8
    max_jump_deg: float = 30.0
    max_jump_ratio: float = 8.0


def geometry_stats(R: np.ndarray, opts: QAOptions = QAOptions()) -> Dict[str, float]:
    """Step angles and axis consistency of consecutive rotations ``(K, 3, 3)``."""
    rel = so3.relative(R[1:], R[:-1])  # camera k-1 to camera k
    steps = so3.angle_of(rel)
    med = float(np.median(steps)) if len(steps) else 0.0
    outliers = 0.0
    if len(steps) >= 3:
        dev = []
        for k in range(len(steps)):  # against the median of an 11-step window around it
            dev.append(abs(steps[k] - np.median(steps[max(0, k - 5):k + 6])))
        tol = np.maximum(opts.step_abs_tol_deg, opts.step_rel_tol * med)
        outliers = float(np.mean(np.asarray(dev) > tol))
    axes = Rotation.from_matrix(rel).as_rotvec()
    norms = np.linalg.norm(axes, axis=1)
    ok = norms > 1e-6
    consistency = 1.0
    if ok.sum() >= 2:
        u = axes[ok] / norms[ok, None]
        ref = u[np.argmax(norms[ok])]
        u = u * np.sign(u @ ref)[:, None]
        consistency = float(np.linalg.norm(u.mean(0)))
    return {"median_step_deg": med, "max_step_deg": float(steps.max()) if len(steps) else 0.0,
            "step_outlier_share": outliers, "axis_consistency": consistency}


def check(registered: int, total: int, reproj_px: Optional[float], R: np.ndarray,
          opts: QAOptions = QAOptions()) -> Tuple[Optional[str], Dict[str, float]]:
    """``(reason or None, stats)``: the first failed check's reason, with every statistic."""
    share = registered / max(total, 1)
    stats = {"registered_share": share, "mean_reproj_error_px": reproj_px if reproj_px is not None else float("nan")}
    if len(R) >= 3:
        stats.update(geometry_stats(R, opts))
    if share < opts.min_registered_share:
        return f"QA: only {registered} of {total} frames registered ({share:.0%} < {opts.min_registered_share:.0%})", stats
    if reproj_px is not None and reproj_px > opts.max_reproj_error_px:
        return f"QA: mean reprojection error {reproj_px:.2f} px > {opts.max_reproj_error_px} px", stats
    jump_limit = max(opts.max_jump_deg, opts.max_jump_ratio * stats.get("median_step_deg", 0.0))
    if stats.get("max_step_deg", 0.0) > jump_limit:
        return (f"QA: a rotation step of {stats['max_step_deg']:.1f}° between consecutive frames "
                f"(limit {jump_limit:.1f}°; typical of front/rear confusion)"), stats
    if stats.get("step_outlier_share", 0.0) > opts.max_step_outlier_share:
        return (f"QA: {stats['step_outlier_share']:.0%} of rotation steps disagree with their neighbours "
                f"(> {opts.max_step_outlier_share:.0%})"), stats
    if stats.get("median_step_deg", 0.0) >= 0.5 and stats.get("axis_consistency", 1.0) < opts.min_axis_consistency:
        return f"QA: rotation axes inconsistent (consistency {stats['axis_consistency']:.2f} < {opts.min_axis_consistency})", stats
    return None, stats
