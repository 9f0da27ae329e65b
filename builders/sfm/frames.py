"""The two pixel frames of a clip's SfM, each with its own camera type.

* **Source frame** (:class:`builders.intrinsics.SourceCamera`): the clip's frames before cropping;
  what the release records (K, focal lengths).
* **Work frame** (:class:`WorkCamera`): source-frame pixels scaled by ``sigma = min(1, median crop
  scale)`` (1 without crops). COLMAP runs here, so its pixel thresholds (RANSAC, triangulation,
  filtering) and the reported reprojection error mean what they mean on the crops features were
  detected on, instead of being tighter by the crop scale; crops that enlarge the object keep
  source-frame pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Dict, List, Optional

import numpy as np

from ..intrinsics import SourceCamera
from .job import CropToSource


@dataclass
class WorkCamera(SourceCamera):
    """The clip's one camera in work-frame pixels (fields as :class:`SourceCamera`)."""


@dataclass
class WorkFrame:
    """``sigma`` (work pixels per source pixel), the camera in work-frame pixels and the crop
    maps into work-frame pixels (``to_work[name] = (s, x0, y0)``: ``x_work = x_crop / s + x0``)."""

    sigma: float
    camera: WorkCamera
    to_work: Optional[Dict[str, CropToSource]]


def work_frame(camera: SourceCamera, to_source: Optional[Dict[str, CropToSource]]) -> WorkFrame:
    """The work frame of a clip whose crops map to the source frame by ``to_source``."""
    sigma = min(1.0, float(np.median([v[0] for v in to_source.values()]))) if to_source else 1.0
    to_work = None
    if to_source:
        to_work = {k: (sc / sigma, x0 * sigma, y0 * sigma) for k, (sc, x0, y0) in to_source.items()}
    return WorkFrame(sigma, WorkCamera(**asdict(camera.scaled(sigma))), to_work)


def attempts_in_source_frame(attempts: List[Dict[str, Any]], sigma: float) -> List[Dict[str, Any]]:
    """The attempts' focal lengths from work-frame to source-frame pixels (in place)."""
    for a in attempts:
        a["start_focal_px"] /= sigma
        if a["focal_px"] is not None:
            a["focal_px"] /= sigma
    return attempts
