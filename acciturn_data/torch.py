"""PyTorch helpers: samples as tensors that ``torch.utils.data.default_collate`` can batch.

``acciturn_data.load(..., format="torch")`` passes every sample through :func:`to_torch`, so
both documented loaders work with torch's default collate::

    ds = acciturn_data.load("path/to/release", split="train", format="torch")
    DataLoader(ds, batch_size=32, sampler=IndexSampler(len(ds), rank, world, shuffle=True))
    DataLoader(ds.stream(), batch_size=32, num_workers=2)

Samples in the default format (PIL images, ``None`` for what is absent) batch with
:func:`collate` (``DataLoader(ds, collate_fn=ds.collate_fn)``), which applies :func:`to_torch`
to each and then the default collate.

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
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import numpy as np
import torch
from PIL import Image

__all__ = ["letterbox", "image_to_tensor", "to_torch", "collate", "hub_weights_file", "torchvision_state_dict"]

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


def collate(batch: Sequence[Any], image_size: int = 224) -> Any:
    """A batch of samples in either format (PIL images and arrays, or ``format="torch"``) as
    ``torch.utils.data.default_collate`` batches them after :func:`to_torch`: images
    ``(B, 3, S, S)`` letterboxed to ``image_size``, matrices ``(B, 3, 3)`` (NaN where absent),
    numbers as float64 tensors, text as lists. Masks are batched when every sample has one and
    left out otherwise (a batch mixing samples with and without masks has no mask)."""
    from torch.utils.data import default_collate

    samples = [to_torch(sample, image_size) for sample in batch]
    if samples and all(isinstance(s, dict) for s in samples) and not all("mask" in s for s in samples):
        samples = [{k: v for k, v in s.items() if k != "mask"} for s in samples]
    return default_collate(samples)


def hub_weights_file(weights: Any) -> Path:
    """Where torchvision keeps the file of ``weights`` (a weights enum member such as
    ``MaskRCNN_ResNet50_FPN_Weights.COCO_V1``): ``<torch hub dir>/checkpoints/<file name>``, the
    hub dir being ``$TORCH_HOME/hub`` (default ``~/.cache/torch/hub``)."""
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name


def torchvision_state_dict(weights: Any, weights_path: Optional["str | Path"] = None) -> Dict[str, torch.Tensor]:
    """The state dict of torchvision ``weights``, as torchvision's weights API gets it.

    From ``weights_path`` when given; otherwise from the torch hub cache
    (:func:`hub_weights_file`), downloaded there on first use (torchvision's URL, its hash
    checked). With ``ACCITURN_OFFLINE=1`` or ``HF_HUB_OFFLINE=1`` nothing is downloaded and a
    missing file raises :class:`~acciturn_data.errors.OfflineError` naming the expected path.
    Files are read with ``weights_only=True`` (tensors only, nothing unpickled beyond them).
    """
    from .errors import MissingDataError, OfflineError
    from .transfer import is_offline

    if weights_path is not None:
        path = Path(weights_path)
        if not path.is_file():
            raise MissingDataError(f"{path}: weights file not found")
        return torch.load(path, map_location="cpu", weights_only=True)
    path = hub_weights_file(weights)
    if not path.is_file() and is_offline():
        raise OfflineError(f"{type(weights).__name__}.{weights.name} weights are not in the torch hub cache ({path}) and "
                           "downloads are off (ACCITURN_OFFLINE / HF_HUB_OFFLINE); put torchvision's file "
                           f"{path.name} there (from {weights.url}), pass weights_path, or allow downloads")
    return torch.hub.load_state_dict_from_url(weights.url, map_location="cpu", progress=False, check_hash=True,
                                              weights_only=True)
