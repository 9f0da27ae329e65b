"""Named, versioned benchmark definitions.

* ``pascal3d-car-voc`` (v1): PASCAL VOC 2012 val cars of PASCAL3D+ 1.1, non-truncated,
  non-occluded, with keypoints (308 objects in the official release).
* ``pascal3d-car-imagenet`` (v1): the ImageNet val cars of PASCAL3D+ 1.1, same filters
  (2712 in the paper).
* ``turntable-heldout`` (v1): a release's test split, scored on relative rotations
  ``R_i R_jᵀ`` of all frame pairs within each clip (no calibration needed).

Each result records the sha256 of the sorted selected ids, so a report states exactly which
items were scored.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
from PIL import Image

from .pascal3d import select_objects


@dataclass
class Item:
    """One benchmark item: ground truth (acciturn convention) and how to get its input crop."""

    image_id: str
    R_gt: np.ndarray
    azimuth_deg: Optional[float]
    group: Optional[str]
    load_crop: Callable[[], Image.Image]


def ids_sha256(ids: List[str]) -> str:
    """sha256 of the sorted ids joined by newlines."""
    return hashlib.sha256("\n".join(sorted(ids)).encode()).hexdigest()


def _crop_loader(path: Path, bbox: tuple) -> Callable[[], Image.Image]:
    def load() -> Image.Image:
        with Image.open(path) as im:
            im = im.convert("RGB")
            x1, y1, x2, y2 = bbox
            box = (max(0, int(round(x1))), max(0, int(round(y1))), min(im.width, int(round(x2))), min(im.height, int(round(y2))))
            return im.crop(box)
    return load


class Benchmark:
    name = ""
    version = 1
    relative = False  # scored on within-clip relative rotations
    description = ""

    def items(self, data: str, split: str = "test") -> List[Item]:
        raise NotImplementedError

    def calibration_items(self, data: str, n: int, seed: int) -> List[Item]:
        raise ValueError(f"benchmark {self.name} has no calibration split")

    def train_ids(self, data: str) -> List[str]:
        """Ids of the calibration (train) split; empty where there is none."""
        return []


class Pascal3DCar(Benchmark):
    def __init__(self, source: str, name: str, description: str) -> None:
        self.source, self.name, self.description = source, name, description

    def _items(self, data: str, split: str) -> List[Item]:
        objs = select_objects(Path(data), self.source, split)
        return [Item(o.image_id, o.R, o.azimuth, None, _crop_loader(o.image_path, o.bbox)) for o in objs]

    def items(self, data: str, split: str = "test") -> List[Item]:
        return self._items(data, "val")

    def train_ids(self, data: str) -> List[str]:
        return [it.image_id for it in self._items(data, "train")]

    def calibration_items(self, data: str, n: int, seed: int) -> List[Item]:
        """``n`` train items drawn with ``seed`` (the paper's 100 PASCAL3D+ train images)."""
        train = self._items(data, "train")
        if n > len(train):
            raise ValueError(f"{self.name}: asked for {n} calibration items, the train split has {len(train)}")
        pick = np.sort(np.random.default_rng(seed).choice(len(train), size=n, replace=False))
        return [train[i] for i in pick]


class TurntableHeldout(Benchmark):
    name = "turntable-heldout"
    relative = True
    description = "test split of a release; relative rotations within each clip"

    def items(self, data: str, split: str = "test") -> List[Item]:
        from ..loader import load

        ds = load(split=split, source=data)
        R = ds.R_sfm()
        rows = ds.rows.to_pydict()
        out = []
        for i, key in enumerate(ds.keys):
            az = rows["azimuth_deg"][i]
            out.append(Item(key, R[i], az, ds.video_ids[i], (lambda i=i: ds[i]["image"])))
        return out


BENCHMARKS: Dict[str, Benchmark] = {
    b.name: b
    for b in (
        Pascal3DCar("pascal", "pascal3d-car-voc", "PASCAL3D+ 1.1 VOC val cars, non-occluded, non-truncated, with keypoints"),
        Pascal3DCar("imagenet", "pascal3d-car-imagenet", "PASCAL3D+ 1.1 ImageNet val cars, non-occluded, non-truncated, with keypoints"),
        TurntableHeldout(),
    )
}


def get_benchmark(name: str) -> Benchmark:
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; known: {', '.join(sorted(BENCHMARKS))}")
    return BENCHMARKS[name]
