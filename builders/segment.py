"""Object masks, pluggable: ``static-background`` (default offline), ``given`` (masks shipped
with the clip), ``maskrcnn`` (torchvision Mask R-CNN, COCO car/bus/truck/airplane/boat; weights
from a local file or the torch hub cache, downloaded there on first use unless
``ACCITURN_OFFLINE=1`` / ``HF_HUB_OFFLINE=1``) and ``none`` (frames already are
object-centred crops on a clean background: the mask is everything that differs from the
border colour).

Every segmenter returns one boolean mask per frame (True = object) or None when the object is
lost; one instance per clip is tracked by keeping, per frame, the component nearest to the
previous frame's object.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
from PIL import Image
from scipy import ndimage

COCO_CLASSES = {"car": 3, "bus": 6, "truck": 8, "airplane": 5, "boat": 9}


def _clean(mask: np.ndarray, prev_center: Optional[np.ndarray], min_pixels: int = 50) -> Optional[np.ndarray]:
    mask = ndimage.binary_opening(mask, iterations=1)
    mask = ndimage.binary_closing(mask, iterations=2)
    labels, n = ndimage.label(mask)
    if n == 0:
        return None
    sizes = ndimage.sum(mask, labels, range(1, n + 1))
    candidates = [k + 1 for k in range(n) if sizes[k] >= min_pixels]
    if not candidates:
        return None
    if prev_center is not None and len(candidates) > 1:
        centers = ndimage.center_of_mass(mask, labels, candidates)
        big = max(sizes[c - 1] for c in candidates)
        # among the large components, the one nearest the object's last position
        scored = [(np.linalg.norm(np.asarray(ctr) - prev_center), c) for ctr, c in zip(centers, candidates)
                  if sizes[c - 1] >= 0.3 * big]
        best = min(scored)[1]
    else:
        best = max(candidates, key=lambda c: sizes[c - 1])
    return ndimage.binary_fill_holes(labels == best)


def static_background(frames: Sequence[Image.Image], background: Optional[Image.Image] = None,
                      threshold: float = 30.0) -> List[Optional[np.ndarray]]:
    """Masks from a static camera: difference to a background plate (given, or the per-pixel
    temporal median of the frames), clean-up, and the tracked largest moving component."""
    arrs = [np.asarray(f, dtype=np.int16) for f in frames]
    bg = np.asarray(background, dtype=np.int16) if background is not None else np.median(np.stack(arrs), axis=0)
    out, center = [], None
    for a in arrs:
        diff = np.abs(a - bg).max(axis=2) > threshold
        m = _clean(diff, center)
        out.append(m)
        if m is not None:
            center = np.asarray(ndimage.center_of_mass(m))
    return out


def given_masks(mask_files: Sequence[Optional[Path]],
                sizes: Optional[Sequence[Tuple[int, int]]] = None) -> List[Optional[np.ndarray]]:
    """Masks shipped with a clip (8-bit, > 127 = object); a missing file or an empty mask is
    None (the frame is dropped). ``sizes`` (``(width, height)`` per frame) are checked against
    each mask's size. An unreadable mask or a size mismatch raises ``ValueError`` naming the file."""
    out = []
    for k, f in enumerate(mask_files):
        if f is None or not Path(f).exists():
            out.append(None)
            continue
        try:
            with Image.open(f) as im:
                m = np.asarray(im.convert("L")) > 127
        except (OSError, ValueError) as exc:
            raise ValueError(f"{f}: not a readable mask image ({type(exc).__name__}: {exc})") from None
        if sizes is not None and (m.shape[1], m.shape[0]) != tuple(sizes[k]):
            raise ValueError(f"{f}: mask is {m.shape[1]}x{m.shape[0]} px, its frame is {sizes[k][0]}x{sizes[k][1]} px")
        out.append(m if m.any() else None)
    return out


def no_segmentation(frames: Sequence[Image.Image], threshold: float = 20.0) -> List[Optional[np.ndarray]]:
    """For object-centred crops on a clean background: pixels that differ from the border colour."""
    out = []
    for f in frames:
        a = np.asarray(f, dtype=np.int16)
        border = np.concatenate([a[0], a[-1], a[:, 0], a[:, -1]])
        m = np.abs(a - np.median(border, axis=0)).max(axis=2) > threshold
        out.append(_clean(m, None) if m.any() else None)
    return out


def maskrcnn_model(weights_path: Optional[str] = None) -> "torch.nn.Module":
    """torchvision's COCO Mask R-CNN (ResNet-50 FPN, ``COCO_V1`` weights) in eval mode.

    Weights come from ``weights_path`` or, as with torchvision's own weights API, from the torch
    hub cache (``$TORCH_HOME/hub/checkpoints``), downloaded there on first use; with
    ``ACCITURN_OFFLINE=1`` (or ``HF_HUB_OFFLINE=1``) a missing file is an error naming the path
    (see :func:`acciturn_data.torch.torchvision_state_dict`)."""
    import torchvision

    from acciturn_data.torch import torchvision_state_dict

    weights = torchvision.models.detection.MaskRCNN_ResNet50_FPN_Weights.COCO_V1
    state = torchvision_state_dict(weights, weights_path)
    model = torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None,
                                                               num_classes=len(weights.meta["categories"]))
    model.load_state_dict(state)
    return model.eval()


def maskrcnn(frames: Sequence[Image.Image], category: str, weights_path: Optional[str] = None,
             score_threshold: float = 0.5) -> List[Optional[np.ndarray]]:
    """torchvision Mask R-CNN (COCO) masks of ``category``; the tracked instance per frame."""
    import torch

    if category not in COCO_CLASSES:
        raise ValueError(f"maskrcnn: category {category!r} is not one of {sorted(COCO_CLASSES)}")
    model = maskrcnn_model(weights_path)
    out, center = [], None
    with torch.no_grad():
        for f in frames:
            x = torch.from_numpy(np.asarray(f, dtype=np.float32) / 255).permute(2, 0, 1)
            pred = model([x])[0]
            keep = (pred["labels"] == COCO_CLASSES[category]) & (pred["scores"] >= score_threshold)
            masks = (pred["masks"][keep, 0] > 0.5).numpy()
            if not len(masks):
                out.append(None)
                continue
            if center is None:
                m = masks[int(np.argmax(masks.reshape(len(masks), -1).sum(1)))]
            else:
                cs = [np.asarray(ndimage.center_of_mass(mm)) for mm in masks]
                m = masks[int(np.argmin([np.linalg.norm(c - center) for c in cs]))]
            out.append(m)
            center = np.asarray(ndimage.center_of_mass(m))
    return out
