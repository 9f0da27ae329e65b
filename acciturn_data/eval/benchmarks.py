"""Named, versioned benchmark definitions.

* ``pascal3d-car-voc`` (v1): PASCAL VOC 2012 val cars of PASCAL3D+ 1.1, non-truncated,
  non-occluded, with keypoints (308 objects in the official release).
* ``pascal3d-car-imagenet`` (v1): the ImageNet val cars of PASCAL3D+ 1.1, same filters
  (2712 in the paper).
* ``turntable-heldout`` (v1): a release's test split, scored on relative rotations
  ``R_i R_jᵀ`` of all frame pairs within each clip (no calibration needed).
* ``synthetic-cars-heldout`` (v1): single rendered images of procedural cars that no training
  recipe uses (written by ``python -m builders.heldout --out DIR``; 300 test images), scored on
  absolute rotations; its 100 calibration images (other unseen instances) serve
  ``--calibrate-on train:100``. The input is the tight box crop of the object mask.

Each result records the sha256 of the sorted selected ids, so a report states exactly which
items were scored.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np
from PIL import Image

from .. import so3
from ..errors import EvalError
from ..hashing import sha256_bytes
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
    return sha256_bytes("\n".join(sorted(ids)).encode())


def _crop(source: "Path | io.BytesIO", bbox: tuple) -> Image.Image:
    """The box ``(x1, y1, x2, y2)`` (pixel edges, rounded, clipped to the image) of an RGB image."""
    with Image.open(source) as im:
        im = im.convert("RGB")
        x1, y1, x2, y2 = bbox
        box = (max(0, int(round(x1))), max(0, int(round(y1))), min(im.width, int(round(x2))), min(im.height, int(round(y2))))
        return im.crop(box)


def _crop_loader(path: Path, bbox: tuple) -> Callable[[], Image.Image]:
    return lambda: _crop(path, bbox)


def _draw(pool: List[Item], n: int, seed: int, asked: str) -> List[Item]:
    """``n`` items of ``pool`` drawn without replacement with ``seed``, in pool order; ``asked``
    starts the error message when the pool is too small."""
    if n > len(pool):
        raise EvalError(f"{asked} has {len(pool)}")
    pick = np.sort(np.random.default_rng(seed).choice(len(pool), size=n, replace=False))
    return [pool[i] for i in pick]


class Benchmark:
    name = ""
    version = 1
    relative = False  # scored on within-clip relative rotations
    description = ""

    def items(self, data: str, split: str = "test") -> List[Item]:
        raise NotImplementedError

    def calibration_items(self, data: str, n: int, seed: int) -> List[Item]:
        raise EvalError(f"benchmark {self.name} has no calibration split")

    def train_ids(self, data: str) -> List[str]:
        """Ids of the calibration (train) split; empty where there is none."""
        return []


class _TwoSplitBenchmark(Benchmark):
    """A benchmark scored on the items of ``scored_split`` whose calibration items are drawn
    from ``calibration_split``; subclasses read a split's items in ``_items``."""

    scored_split = "test"
    calibration_split = "train"

    def _items(self, data: str, split: str) -> List[Item]:
        raise NotImplementedError

    def _calibration_pool(self, data: str) -> str:
        """How an error message names the calibration pool."""
        return f"the {self.calibration_split} split"

    def items(self, data: str, split: str = "test") -> List[Item]:
        return self._items(data, self.scored_split)

    def train_ids(self, data: str) -> List[str]:
        return [it.image_id for it in self._items(data, self.calibration_split)]

    def calibration_items(self, data: str, n: int, seed: int) -> List[Item]:
        """``n`` items of the calibration split drawn with ``seed``."""
        return _draw(self._items(data, self.calibration_split), n, seed,
                     f"{self.name}: asked for {n} calibration items, {self._calibration_pool(data)}")


class Pascal3DCar(_TwoSplitBenchmark):
    """PASCAL3D+ cars: scored on val, calibrated on train items (the paper's 100 train images)."""

    scored_split = "val"
    calibration_split = "train"

    def __init__(self, source: str, name: str, description: str) -> None:
        self.source, self.name, self.description = source, name, description

    def _items(self, data: str, split: str) -> List[Item]:
        objs = select_objects(Path(data), self.source, split)
        return [Item(o.image_id, o.R, o.azimuth, None, _crop_loader(o.image_path, o.bbox)) for o in objs]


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


class SyntheticHeldout(_TwoSplitBenchmark):
    """A folder written by ``builders.heldout``: ``benchmark.json`` (name, version, the sha256 of
    each list), ``test.jsonl`` (scored), ``calibration.jsonl`` (the calibration split; all 100
    with the default ``train:100``) and ``images/``. Rows give ``image_id``, ``file``, ``sha256`` of the image, ``bbox_xyxy``
    (integer pixel edges) and ``R`` (camera-from-object, OpenCV axes); the lists are checked
    against their recorded sha256 and every image against its own when it is loaded."""

    version = 1
    scored_split = "test"
    calibration_split = "calibration"

    def __init__(self, name: str, description: str) -> None:
        self.name, self.description = name, description

    def _calibration_pool(self, data: str) -> str:
        return str(data)

    def _meta(self, root: Path) -> Dict:
        path = root / "benchmark.json"
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise EvalError(f"{path}: not found; write the benchmark with python -m builders.heldout --out {root}") from None
        except (OSError, ValueError) as exc:
            raise EvalError(f"{path}: cannot read it ({exc})") from None
        if not isinstance(meta, dict) or meta.get("benchmark") != self.name:
            raise EvalError(f"{path}: is not a {self.name} benchmark (benchmark = {meta.get('benchmark') if isinstance(meta, dict) else None!r})")
        if meta.get("version") != self.version:
            raise EvalError(f"{path}: version {meta.get('version')!r}; this library reads version {self.version}")
        return meta

    def _items(self, data: str, split: str) -> List[Item]:
        root = Path(data)
        meta = self._meta(root)
        name = f"{split}.jsonl"
        path = root / name
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise EvalError(f"{path}: cannot read it ({exc.strerror})") from None
        expected = meta.get("files", {}).get(name)
        if sha256_bytes(raw) != expected:
            raise EvalError(f"{path}: its sha256 differs from the one in benchmark.json (the ground truth was changed)")
        items = []
        for n, line in enumerate(raw.decode("utf-8").splitlines(), 1):
            try:
                row = json.loads(line)
                R = np.asarray(row["R"], dtype=np.float64).reshape(3, 3)
                bbox = tuple(float(v) for v in row["bbox_xyxy"])
                image, sha, image_id, az = root / row["file"], str(row["sha256"]), str(row["image_id"]), float(row["azimuth"])
            except (ValueError, KeyError, TypeError) as exc:
                raise EvalError(f"{path}: line {n}: not a benchmark row ({type(exc).__name__}: {exc})") from None
            if len(bbox) != 4 or not bool(so3.is_rotation(R, atol=1e-6)):
                raise EvalError(f"{path}: line {n}: bbox_xyxy needs 4 numbers and R must be a rotation")
            if root.resolve() not in image.resolve().parents:
                raise EvalError(f"{path}: line {n}: file {row['file']!r} lies outside {root}")
            items.append(Item(image_id, R, az, None, _checked_crop_loader(image, sha, bbox)))
        return items


def _checked_crop_loader(path: Path, sha256: str, bbox: tuple) -> Callable[[], Image.Image]:
    def load() -> Image.Image:
        data = path.read_bytes()
        if sha256_bytes(data) != sha256:
            raise EvalError(f"{path}: its sha256 differs from the benchmark's record")
        return _crop(io.BytesIO(data), bbox)
    return load


BENCHMARKS: Dict[str, Benchmark] = {
    b.name: b
    for b in (
        Pascal3DCar("pascal", "pascal3d-car-voc", "PASCAL3D+ 1.1 VOC val cars, non-occluded, non-truncated, with keypoints"),
        Pascal3DCar("imagenet", "pascal3d-car-imagenet", "PASCAL3D+ 1.1 ImageNet val cars, non-occluded, non-truncated, with keypoints"),
        TurntableHeldout(),
        SyntheticHeldout("synthetic-cars-heldout", "single rendered images of procedural cars unseen in training "
                         "(builders.heldout); 100 calibration images of other unseen cars"),
    )
}


def get_benchmark(name: str) -> Benchmark:
    if name not in BENCHMARKS:
        raise EvalError(f"unknown benchmark {name!r}; known: {', '.join(sorted(BENCHMARKS))}")
    return BENCHMARKS[name]
