"""Model inputs: resize (longer side to ``size``) and zero-pad to ``size × size``, ImageNet
normalisation; stage-2 augmentation with the matching label transforms.

Label rules (checked by projection in the tests): a horizontal flip maps azimuth → −azimuth
and in-plane → −in-plane; rotating the image content counter-clockwise on screen by ``r``
degrees (``PIL.Image.rotate(r)``) maps in-plane → in-plane + r. For stage 1, a horizontal flip
of both crops of a pair maps each rotation to ``M R M`` with ``M = diag(-1, 1, 1)`` (camera-
from-object), so the pair's relative rotation ``R_i R_jᵀ`` becomes ``M R_i R_jᵀ M``: exact for
a category with a left-right mirror symmetry (cars, aeroplanes).

Appearance augmentation (:func:`appearance`) changes no label: colour jitter, and a background
replaced outside the object mask, so that neither paint colour nor a clip's static background
can identify a clip.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
from PIL import Image, ImageEnhance, ImageOps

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


MIRROR = np.diag([-1.0, 1.0, 1.0])  # a horizontal image flip in OpenCV camera axes
MIN_TURN_DEG = 20.0  # a clip whose frames span less has no turn axis to speak of


def turn_up_vectors(R_sfm: np.ndarray, video_ids: "list | np.ndarray") -> np.ndarray:
    """Per sample, its clip's turn axis in the sample's camera axes, ``(N, 3)`` unit vectors:
    ``R_sfm_i @ so3.turn_axis(R_sfm of the clip)``, pointing up in the image (negative OpenCV y
    on average over the clip). For an object turning about its own up axis (a car on a road, a
    turntable) this is the object's up axis seen from the camera, whatever the clip's SfM frame.
    NaN rows for clips whose rotations span less than :data:`MIN_TURN_DEG` from their first frame."""
    from ..partition import group_positions

    R_sfm = np.asarray(R_sfm, dtype=np.float64)
    up = np.full((len(R_sfm), 3), np.nan)
    for idx in group_positions(list(video_ids)).values():
        R = R_sfm[idx]
        if so3.geodesic_deg(R[:1], R).max() >= MIN_TURN_DEG:
            up[idx] = R @ so3.turn_axis(R)
    return up


def flip_pair(a: Image.Image, b: Image.Image, R_a: np.ndarray, R_b: np.ndarray
              ) -> Tuple[Image.Image, Image.Image, np.ndarray, np.ndarray]:
    """Both crops of a pair mirrored, with rotations ``M R M`` (their relative rotation mirrored;
    a camera-axes vector ``v`` becomes ``M v``)."""
    return ImageOps.mirror(a), ImageOps.mirror(b), MIRROR @ R_a @ MIRROR, MIRROR @ R_b @ MIRROR


def _smooth_field(rng: np.random.Generator, size: Tuple[int, int]) -> Image.Image:
    """A random smooth RGB image: a 4×4 grid of random colours, bicubically upsampled."""
    grid = rng.integers(0, 256, size=(4, 4, 3), dtype=np.uint8)
    return Image.fromarray(grid, "RGB").resize(size, Image.BICUBIC)


def appearance(image: Image.Image, mask: "Image.Image | None", rng: np.random.Generator, jitter: float = 0.0,
               background: str = "keep") -> Image.Image:
    """Label-free augmentation of an RGB crop: with ``background="random"`` and a mask (``L``,
    255 = object), the pixels outside the object become a random smooth colour field; with
    ``jitter`` = s > 0, brightness, contrast and saturation are scaled by factors drawn from
    [1 − s, 1 + s] and the hue is turned by up to ±s/2 of the colour circle."""
    if background not in ("keep", "random"):
        raise ValueError(f"background must be 'keep' or 'random', not {background!r}")
    image = image.convert("RGB")
    if background == "random" and mask is not None:
        fill = _smooth_field(rng, image.size)
        image = Image.composite(image, fill, mask.convert("L").resize(image.size, Image.NEAREST))
    if jitter > 0:
        for enhance in (ImageEnhance.Brightness, ImageEnhance.Contrast, ImageEnhance.Color):
            image = enhance(image).enhance(float(rng.uniform(1 - jitter, 1 + jitter)))
        shift = int(round(rng.uniform(-jitter / 2, jitter / 2) * 255))
        if shift:
            h, s, v = image.convert("HSV").split()
            h = h.point(lambda x: (x + shift) % 256)
            image = Image.merge("HSV", (h, s, v)).convert("RGB")
    return image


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
