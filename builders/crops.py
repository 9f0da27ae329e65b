"""Square crops around the object mask, with the crop's intrinsics.

The crop box is a square of side ``max(w, h) · (1 + 2·margin)`` centred on the mask's bounding
box, in source-frame pixels (origin at the top-left corner of the top-left pixel); parts
outside the frame are zero-filled. Resizing the box to ``size`` pixels maps a source point x to
``(x - x0) · size / side``: the crop is a scale and a shift of its frame, no rotation, so
``K_crop = T @ K`` with ``T = diag(s, s, 1) @ [[1, 0, -x0], [0, 1, -y0], [0, 0, 1]]`` and the
crop's camera rotation is its frame's (SfM works in source-frame pixels, see :mod:`builders.sfm`).
A frame is dropped as ``cut by border`` when the mask touches the frame's edge, ``too small``
when its box is shorter than ``min_side`` pixels, and ``lost`` when there is no mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np
from PIL import Image


@dataclass
class Crop:
    image: Image.Image  # unmasked crop (training)
    masked: Image.Image  # background zeroed (SfM)
    mask: Image.Image  # 8-bit, 255 = object
    K: Optional[np.ndarray]  # crop intrinsics when the source K is known, else None
    bbox_xyxy: Tuple[float, float, float, float]
    T: np.ndarray  # 3×3 source-frame pixels → crop pixels


def drop_reason(mask: Optional[np.ndarray], min_side: int = 24, border: int = 1) -> Optional[str]:
    """Why a frame's mask cannot give a crop, or None when it can."""
    if mask is None or not mask.any():
        return "lost"
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    if xs.min() < border or ys.min() < border or xs.max() >= w - border or ys.max() >= h - border:
        return "cut by border"
    if max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1) < min_side:
        return "too small"
    return None


def crop_transform(bbox_xyxy: Sequence[float], size: int) -> np.ndarray:
    """3×3 map from source-frame pixels to the pixels of a ``size``-pixel crop of the square box."""
    x0, y0, x1, _ = bbox_xyxy
    s = size / (x1 - x0)
    return np.array([[s, 0, -s * x0], [0, s, -s * y0], [0, 0, 1.0]])


def make_crop(frame: Image.Image, mask: np.ndarray, K: Optional[np.ndarray] = None, size: int = 256,
              margin: float = 0.1) -> Crop:
    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0) * (1 + 2 * margin)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    box = (cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2)
    # Image.transform with an affine map samples the box exactly (sub-pixel, zero outside)
    s = size / side
    coeffs = (1 / s, 0, box[0], 0, 1 / s, box[1])
    img = frame.transform((size, size), Image.AFFINE, coeffs, resample=Image.BILINEAR, fillcolor=(0, 0, 0))
    m = Image.fromarray(mask.astype(np.uint8) * 255).transform((size, size), Image.AFFINE, coeffs, resample=Image.NEAREST)
    masked = Image.fromarray(np.where(np.asarray(m)[..., None] > 127, np.asarray(img), 0).astype(np.uint8))
    T = crop_transform(box, size)
    return Crop(img, masked, m, None if K is None else T @ K, tuple(float(v) for v in box), T)
