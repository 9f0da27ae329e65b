"""Reading PASCAL3D+ (release 1.1) car annotations for the benchmark.

Expected tree under ``root`` (the extracted official archive)::

    Annotations/car_pascal/<id>.mat      Annotations/car_imagenet/<id>.mat
    Images/car_pascal/<id>.jpg           Images/car_imagenet/<id>.JPEG
    Image_sets/car_imagenet_{train,val}.txt
    PASCAL/VOCdevkit/VOC2012/ImageSets/Main/car_{train,val}.txt   ("<id> <label>" lines)

Each ``.mat`` holds ``record`` with ``objects``; an object has ``class``, ``bbox``
(x1, y1, x2, y2, pixels), ``truncated``, ``occluded``, ``difficult``, ``anchors`` (keypoints) and
``viewpoint`` with ``azimuth``, ``elevation``, ``theta`` (degrees), ``distance`` and the
``azimuth_coarse`` / ``elevation_coarse`` fallbacks, used when the fine values are absent or
``distance == 0`` (no fine annotation). Objects whose azimuth, elevation and theta are all 0 are
unannotated and skipped.

Selection (PoseContrast's protocol): the PASCAL train set excludes the VOC val ids; train
items drop ``difficult`` objects and ``elevation == 90``; test (val) items keep only
``truncated == 0``, ``occluded == 0`` and objects with keypoints.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, List, Optional

import numpy as np
import scipy.io

from .. import so3
from ..errors import EvalError, MissingDataError


@dataclass
class Pascal3DObject:
    """One annotated object. Angles in degrees; ``bbox`` is (x1, y1, x2, y2) in pixels."""

    image_id: str
    image_name: str
    object_index: int
    image_path: Path
    bbox: tuple
    azimuth: float
    elevation: float
    theta: float
    truncated: bool
    occluded: bool
    difficult: bool
    has_keypoints: bool

    @property
    def R(self) -> np.ndarray:
        """Ground-truth camera-from-object rotation (acciturn convention)."""
        return so3.euler_to_matrix(self.azimuth, self.elevation, self.theta, degrees=True)


def _field(obj: Any, name: str, default: Any = None) -> Any:
    if obj is None:
        return default
    value = getattr(obj, name, default)
    if isinstance(value, np.ndarray) and value.size == 0:
        return default
    return value


def _scalar(x: Any, default: float = 0.0) -> float:
    if x is None:
        return default
    arr = np.asarray(x, dtype=np.float64).ravel()
    return float(arr[0]) if arr.size else default


def read_annotation(mat_path: Path, image_dir: Path, category: str = "car") -> List[Pascal3DObject]:
    """All annotated objects of ``category`` in one PASCAL3D+ ``.mat`` file."""
    try:
        mat = scipy.io.loadmat(str(mat_path), squeeze_me=True, struct_as_record=False)
    except Exception as exc:  # scipy raises several types for unreadable files
        raise EvalError(f"{mat_path}: unreadable annotation ({exc})") from None
    if "record" not in mat:
        raise EvalError(f"{mat_path}: no 'record' struct")
    record = mat["record"]
    objects = np.atleast_1d(_field(record, "objects", np.array([])))
    name = mat_path.stem
    filename = str(_field(record, "filename", name + ".jpg"))
    out = []
    for i, obj in enumerate(objects):
        if str(_field(obj, "class", "")) != category:
            continue
        vp = _field(obj, "viewpoint")
        if vp is None:
            continue
        distance = _scalar(_field(vp, "distance"), 0.0)
        fine_a, fine_e = _field(vp, "azimuth"), _field(vp, "elevation")
        if fine_a is None or fine_e is None or distance == 0:
            a, e = _scalar(_field(vp, "azimuth_coarse")), _scalar(_field(vp, "elevation_coarse"))
        else:
            a, e = _scalar(fine_a), _scalar(fine_e)
        t = _scalar(_field(vp, "theta"))
        if a == 0 and e == 0 and t == 0:
            continue
        anchors = _field(obj, "anchors")
        has_kp = anchors is not None and not (isinstance(anchors, np.ndarray) and anchors.size == 0)
        bbox = tuple(float(v) for v in np.asarray(_field(obj, "bbox"), dtype=np.float64).ravel()[:4])
        out.append(Pascal3DObject(
            image_id=f"{name}_{i}", image_name=name, object_index=i, image_path=image_dir / filename,
            bbox=bbox, azimuth=a, elevation=e, theta=t,
            truncated=bool(_scalar(_field(obj, "truncated"))), occluded=bool(_scalar(_field(obj, "occluded"))),
            difficult=bool(_scalar(_field(obj, "difficult"))), has_keypoints=has_kp,
        ))
    return out


def _read_ids(path: Path) -> List[str]:
    if not path.is_file():
        raise MissingDataError(f"{path}: image set list not found (is --data the PASCAL3D+_release1.1 folder?)")
    return [line.split()[0] for line in path.read_text().splitlines() if line.strip()]


def image_set(root: Path, source: str, split: str, category: str = "car") -> List[str]:
    """Image names of ``split`` (train | val) for ``source`` (pascal | imagenet)."""
    if source == "imagenet":
        return _read_ids(root / "Image_sets" / f"{category}_imagenet_{split}.txt")
    main = root / "PASCAL" / "VOCdevkit" / "VOC2012" / "ImageSets" / "Main"
    val = _read_ids(main / f"{category}_val.txt")
    if split == "val":
        return val
    val_set = set(val)
    return [i for i in _read_ids(main / f"{category}_train.txt") if i not in val_set]


def select_objects(root: Path, source: str, split: str, category: str = "car",
                   limit_ids: Optional[List[str]] = None) -> List[Pascal3DObject]:
    """Objects of a split after the protocol's filters, in image-set order."""
    root = Path(root)
    ann_dir = root / "Annotations" / f"{category}_{source}"
    img_dir = root / "Images" / f"{category}_{source}"
    if not ann_dir.is_dir():
        raise MissingDataError(f"{ann_dir}: annotation folder not found (is --data the PASCAL3D+_release1.1 folder?)")
    names = image_set(root, source, split, category) if limit_ids is None else limit_ids
    out = []
    for name in names:
        mat = ann_dir / f"{name}.mat"
        if not mat.is_file():
            continue  # VOC lists hold images without this category's annotation
        for obj in read_annotation(mat, img_dir, category):
            if split == "val":
                if obj.truncated or obj.occluded or not obj.has_keypoints:
                    continue
            elif obj.difficult or obj.elevation == 90:
                continue
            out.append(obj)
    return out
