"""Model inputs: resize (longer side to ``size``) and zero-pad to ``size × size``, ImageNet
normalisation; stage-2 augmentation with the matching label transforms.

Label rules (checked by projection in the tests): a horizontal flip maps azimuth → −azimuth
and in-plane → −in-plane; rotating the image content counter-clockwise on screen by ``r``
degrees (``PIL.Image.rotate(r)``) maps in-plane → in-plane + r.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
from PIL import Image, ImageOps

from .. import so3
from ..torch import image_to_tensor
from ..torch import letterbox as _letterbox

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def letterbox(image: Image.Image, size: int) -> Image.Image:
    """Resize so the longer side is ``size`` and zero-pad (centred) to a square (RGB)."""
    return _letterbox(image.convert("RGB"), size)


def to_tensor(image: Image.Image, size: int) -> torch.Tensor:
    """``(3, size, size)`` float32, ImageNet-normalised."""
    x = image_to_tensor(image, size)
    return (x - torch.from_numpy(MEAN)[:, None, None]) / torch.from_numpy(STD)[:, None, None]


def augment(image: Image.Image, angles_deg: np.ndarray, rng: np.random.Generator, flip: bool = True,
            max_inplane_deg: float = 0.0) -> Tuple[Image.Image, np.ndarray]:
    """Random horizontal flip and in-plane rotation with their label transforms.

    ``angles_deg`` is ``(azimuth, elevation, in-plane)``; returns the new image and angles.
    """
    a, e, t = (float(v) for v in angles_deg)
    if flip and rng.random() < 0.5:
        image = ImageOps.mirror(image)
        a, t = -a, -t
    if max_inplane_deg > 0:
        r = float(rng.uniform(-max_inplane_deg, max_inplane_deg))
        image = image.rotate(r, resample=Image.BILINEAR)
        t = t + r
    return image, np.array([float(so3.wrap_deg(a)), e, float(so3.wrap_deg(t))])
