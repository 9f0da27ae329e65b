"""The source camera of a clip: given intrinsics, or a focal-length prior to be refined by SfM.

All numbers are in **source-frame pixels** (the clip's frames before cropping), origin at the
top-left corner of the top-left pixel (COLMAP's convention; a pixel centre is at ``+0.5``).
The horizontal field of view is ``fov = 2·atan(width / (2·f))``.

A clip gets one camera, shared by all its frames (a video has one lens). Where the prior
comes from, first match wins:

1. ``clip-list``: ``fx, fy, cx, cy`` all given in the clip list → the camera is **fixed**
   (``given = True``) and SfM does not refine it;
2. ``clip-list-fov``: a ``fov_deg`` or ``focal_px`` column for the clip, or ``fx`` (and ``fy``)
   without ``cx, cy`` → a prior;
3. ``recipe-fov``: the build configuration's ``focal_prior_fov_deg`` → a prior;
4. ``video-metadata``: a 35 mm-equivalent focal length in the video's metadata, where PyAV
   exposes one (phones write e.g. ``com.apple.quicktime.camera.focal_length.35mm_equivalent``),
   or the EXIF ``FocalLengthIn35mmFilm`` of a folder's first photo → a prior;
5. ``default-fov``: :data:`DEFAULT_FOV_DEG` → a prior.

A prior only initialises bundle adjustment, which refines the focal length (principal point
fixed at the frame centre unless ``cx, cy`` are given; radial distortion off unless asked for).
When the camera is doubtful (no model, an implausible focal, or camera checks that QA would
reject), SfM restarts from each of :data:`RESTART_FOVS_DEG` and keeps the best-supported model.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from typing import Any, Dict, Optional, Tuple

import numpy as np

DEFAULT_FOV_DEG = 60.0
RESTART_FOVS_DEG = (30.0, 50.0, 70.0)
# Horizontal field of view a refined focal may have. Above 100° a pinhole camera without a
# distortion term describes no real lens: lenses that wide (full-frame 15 mm and shorter, phone
# ultra-wides) bend straight lines strongly, and such frames are either distorted (which the model
# cannot fit) or corrected by cropping to below ~100°. Wrong self-calibrations collapse to wide
# fields of view (116° and 122° seen on clips registered at under 0.6 px with 21-65° errors). With
# a radial term fitted, up to MAX_FOV_WITH_DISTORTION_DEG is believed.
PLAUSIBLE_FOV_DEG = (5.0, 100.0)
MAX_FOV_WITH_DISTORTION_DEG = 130.0
FULL_FRAME_WIDTH_MM = 36.0  # a 35 mm-equivalent focal length is relative to this width


def focal_from_fov(width: float, fov_deg: float) -> float:
    """Focal length (pixels) of a pinhole camera ``width`` pixels wide with horizontal FOV ``fov_deg``.

    Every K from a field of view (priors, restarts, renders) comes from here; it uses numpy's
    tangent (``math.tan`` differs from it in the last bit for a few angles)."""
    return float(float(width) / 2.0 / np.tan(np.radians(fov_deg) / 2.0))


def fov_from_focal(width: float, focal_px: float) -> float:
    """Horizontal field of view (degrees) of a pinhole camera ``width`` pixels wide."""
    return math.degrees(2.0 * math.atan(float(width) / 2.0 / float(focal_px)))


def intrinsics_from_fov(width: int, height: int, fov_deg: float) -> np.ndarray:
    """3×3 K with square pixels, principal point at the frame centre, horizontal FOV ``fov_deg``."""
    f = focal_from_fov(width, fov_deg)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


@dataclass
class SourceCamera:
    """The one camera of a clip, in source-frame pixels.

    ``given``: the intrinsics are known and stay fixed (``fx, fy, cx, cy`` all set). Otherwise
    ``focal_prior_px`` only initialises SfM, which refines one focal length (square pixels).
    ``focal_source`` says where the prior came from (see the module docstring).
    """

    width: int
    height: int
    given: bool
    focal_prior_px: float
    focal_source: str
    fx: Optional[float] = None
    fy: Optional[float] = None
    cx: Optional[float] = None
    cy: Optional[float] = None
    distortion: bool = False

    @property
    def principal_point(self) -> Tuple[float, float]:
        return (self.cx if self.cx is not None else self.width / 2.0,
                self.cy if self.cy is not None else self.height / 2.0)

    def K(self, focal_px: Optional[float] = None) -> np.ndarray:
        """3×3 intrinsics; ``focal_px`` replaces the prior for an unknown camera."""
        cx, cy = self.principal_point
        if self.given:
            return np.array([[self.fx, 0.0, cx], [0.0, self.fy, cy], [0.0, 0.0, 1.0]])
        f = self.focal_prior_px if focal_px is None else float(focal_px)
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    def scaled(self, sigma: float) -> "SourceCamera":
        """The same camera for the frame scaled by ``sigma`` (pixel sizes rounded, the principal
        point kept exact)."""
        cx, cy = self.principal_point
        mul = lambda v: None if v is None else v * sigma  # noqa: E731
        return SourceCamera(max(1, round(self.width * sigma)), max(1, round(self.height * sigma)), self.given,
                            self.focal_prior_px * sigma, self.focal_source, mul(self.fx), mul(self.fy),
                            cx * sigma, cy * sigma, self.distortion)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)


_FOCAL_35MM_KEY = re.compile(r"focal.?length.*35|35.?mm", re.IGNORECASE)


def focal_35mm_from_metadata(metadata: Dict[str, str]) -> Optional[float]:
    """A 35 mm-equivalent focal length (mm) from container/stream metadata, or None."""
    for key, value in metadata.items():
        if _FOCAL_35MM_KEY.search(key):
            m = re.search(r"[0-9]+(?:\.[0-9]+)?", str(value))
            if m and 5.0 <= float(m.group()) <= 2000.0:
                return float(m.group())
    return None


def video_focal_35mm(path: str) -> Optional[float]:
    """The 35 mm-equivalent focal length PyAV exposes for a video file, or None."""
    import av

    try:
        with av.open(path) as container:
            meta = dict(container.metadata)
            for stream in container.streams.video:
                meta.update(stream.metadata)
    except Exception:  # an unreadable video fails later, when its frames are read, with its own reason
        return None
    return focal_35mm_from_metadata(meta)


def image_focal_35mm(path: str) -> Optional[float]:
    """The EXIF ``FocalLengthIn35mmFilm`` of a photo (mm), or None."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            value = im.getexif().get_ifd(0x8769).get(0xA405)
    except Exception:  # an unreadable image fails later, when its frames are read, with its own reason
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if 5.0 <= f <= 2000.0 else None


def source_camera(width: int, height: int, *, fx: Optional[float] = None, fy: Optional[float] = None,
                  cx: Optional[float] = None, cy: Optional[float] = None, fov_deg: Optional[float] = None,
                  focal_px: Optional[float] = None, recipe_fov_deg: Optional[float] = None,
                  focal_35mm: Optional[float] = None, distortion: bool = False) -> SourceCamera:
    """The clip's camera from what is known about it, in the order of the module docstring."""
    if None not in (fx, fy, cx, cy):
        return SourceCamera(width, height, True, float(fx), "clip-list", float(fx), float(fy), float(cx), float(cy))
    pp = dict(cx=cx, cy=cy) if None not in (cx, cy) else {}
    if focal_px is None and fx is not None:  # a focal without the rest of K: a prior, not a fixed camera
        focal_px = float(fx) if fy is None else (float(fx) + float(fy)) / 2
    if focal_px is not None:
        prior, source = float(focal_px), "clip-list-fov"
    elif fov_deg is not None:
        prior, source = focal_from_fov(width, fov_deg), "clip-list-fov"
    elif recipe_fov_deg is not None:
        prior, source = focal_from_fov(width, recipe_fov_deg), "recipe-fov"
    elif focal_35mm is not None:
        prior, source = float(width) * focal_35mm / FULL_FRAME_WIDTH_MM, "video-metadata"
    else:
        prior, source = focal_from_fov(width, DEFAULT_FOV_DEG), "default-fov"
    return SourceCamera(width, height, False, prior, source, distortion=distortion, **pp)
