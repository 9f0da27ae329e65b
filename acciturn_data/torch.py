"""PyTorch helpers: samples as tensors that ``torch.utils.data.default_collate`` can batch.

``acciturn_data.load(..., format="torch")`` passes every sample through :func:`to_torch`, so
both documented loaders work with torch's default collate::

    ds = acciturn_data.load("path/to/release", split="train", format="torch")
    DataLoader(ds, batch_size=32, sampler=IndexSampler(len(ds), rank, world, shuffle=True))
    DataLoader(ds.stream(), batch_size=32, num_workers=2)

Crops differ in size, so the image is letterboxed: resized so that its longer side is
``image_size`` and zero-padded (centred) to ``image_size × image_size``; values are float32 in
[0, 1], channels first (what ``torchvision.transforms.functional.to_tensor`` gives), not
normalised. Rotations stay camera-from-object in OpenCV axes (float64); a missing value (no
``R_gt`` on real clips, no ``R_cali`` before calibration) is NaN, never ``None``, because the
default collate cannot batch ``None``. ``K`` is the crop's intrinsics, not adjusted to the
letterbox.

This module imports torch; ``import acciturn_data`` never does.
"""

from __future__ import annotations

import math
from typing import Any, Dict

import numpy as np
import torch
from PIL import Image

__all__ = ["letterbox", "image_to_tensor", "to_torch"]

_MATRICES = ("R_sfm", "R_cali", "R_gt", "K")
_FLOATS = ("azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg")


def letterbox(image: Image.Image, size: int, resample: int = Image.BILINEAR) -> Image.Image:
    """Resize so that the longer side is ``size`` pixels and zero-pad (centred) to
    ``size × size``; the image keeps its mode (masks: use ``resample=Image.NEAREST``)."""
    scale = size / max(image.size)
    w, h = max(1, round(image.width * scale)), max(1, round(image.height * scale))
    resized = image.resize((w, h), resample)
    canvas = Image.new(image.mode, (size, size))
    canvas.paste(resized, ((size - w) // 2, (size - h) // 2))
    return canvas


def image_to_tensor(image: Image.Image, size: int) -> torch.Tensor:
    """``(3, size, size)`` float32 in [0, 1]: the RGB image letterboxed to ``size``."""
    arr = np.asarray(letterbox(image.convert("RGB"), size), dtype=np.float32) / 255.0
    return torch.from_numpy(arr.transpose(2, 0, 1).copy())


def to_torch(sample: Any, image_size: int = 224) -> Any:
    """A sample dict with tensors instead of PIL images and arrays (see the module docstring);
    anything that is not a dict (what a user ``transform`` returned) is returned unchanged."""
    if not isinstance(sample, dict):
        return sample
    out: Dict[str, Any] = dict(sample)
    if isinstance(sample.get("image"), Image.Image):
        out["image"] = image_to_tensor(sample["image"], image_size)
    mask = sample.get("mask")
    if isinstance(mask, Image.Image):
        out["mask"] = torch.from_numpy(np.asarray(letterbox(mask.convert("L"), image_size, Image.NEAREST)) > 127)
    elif "mask" in out and mask is None:
        del out["mask"]
    for k in _MATRICES:
        if k in sample:
            v = sample[k]
            out[k] = torch.full((3, 3), math.nan, dtype=torch.float64) if v is None else torch.as_tensor(
                np.asarray(v, dtype=np.float64))
    for k in _FLOATS:
        if k in sample:
            out[k] = math.nan if sample[k] is None else float(sample[k])
    if "bbox_xyxy" in sample:
        box = sample["bbox_xyxy"]
        out["bbox_xyxy"] = torch.full((4,), math.nan, dtype=torch.float64) if box is None else torch.as_tensor(
            np.asarray(box, dtype=np.float64))
    return out
