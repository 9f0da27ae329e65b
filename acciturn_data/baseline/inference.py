"""A trained network applied to images: camera-from-object rotations ``(N, 3, 3)`` (OpenCV
axes; stage 1 in the network's own object frame, stage 2 from the decoded Euler angles in
degrees). :mod:`.predict` builds on this for releases and folders of images."""

from __future__ import annotations

from typing import Any, List

import numpy as np
import torch

from .checkpoints import load_checkpoint
from .data import to_tensor
from .stages import get_stage


def predict_images(model: torch.nn.Module, stage: str, images: List[Any], size: int, batch_size: int = 64) -> np.ndarray:
    """Camera-from-object rotations ``(N, 3, 3)`` for PIL images, each letterboxed to ``size``
    pixels (stage 1: the network's own frame; stage 2: from the decoded Euler angles)."""
    steps = get_stage(stage)
    out = []
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            x = torch.stack([to_tensor(im, size) for im in images[start : start + batch_size]])
            out.append(steps.rotations(model(x)))
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


__all__ = ["load_checkpoint", "predict_images"]
