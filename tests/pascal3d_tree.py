"""Writes small PASCAL3D+ release-1.1 trees (official .mat layout) for tests."""

from pathlib import Path

import numpy as np
import scipy.io
from PIL import Image

FIELDS = [("class", "O"), ("bbox", "O"), ("viewpoint", "O"), ("truncated", "O"), ("occluded", "O"),
          ("difficult", "O"), ("anchors", "O"), ("cad_index", "O")]


def viewpoint(a, e, t, distance=5.0, coarse=None, fine=True):
    vp = {"theta": float(t), "distance": float(distance), "px": 50.0, "py": 40.0, "focal": 1.0}
    if fine:
        vp["azimuth"], vp["elevation"] = float(a), float(e)
    ca, ce = coarse if coarse is not None else (a, e)
    vp["azimuth_coarse"], vp["elevation_coarse"] = float(ca), float(ce)
    return vp


def obj(a, e, t, cls="car", truncated=0, occluded=0, difficult=0, keypoints=True, bbox=(10, 8, 70, 60), **vp):
    anchors = {"left_front_wheel": {"location": np.array([20.0, 30.0]), "status": 1}} if keypoints else np.array([])
    return (cls, np.array(bbox, dtype=float), viewpoint(a, e, t, **vp), truncated, occluded, difficult, anchors, 1)


def write_image_record(root: Path, source: str, name: str, objects, size=(100, 80), seed=0):
    ann = root / "Annotations" / f"car_{source}"
    img = root / "Images" / f"car_{source}"
    ann.mkdir(parents=True, exist_ok=True)
    img.mkdir(parents=True, exist_ok=True)
    ext = "jpg" if source == "pascal" else "JPEG"
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 255, size=(size[1], size[0], 3), dtype=np.uint8)).save(img / f"{name}.{ext}", format="JPEG")
    arr = np.zeros((1, len(objects)), dtype=FIELDS)
    for i, o in enumerate(objects):
        arr[0, i] = o
    record = {"filename": f"{name}.{ext}", "size": {"width": size[0], "height": size[1], "depth": 3}, "objects": arr}
    scipy.io.savemat(str(ann / f"{name}.mat"), {"record": record})


def write_lists(root: Path, voc_train, voc_val, imagenet_train, imagenet_val):
    main = root / "PASCAL" / "VOCdevkit" / "VOC2012" / "ImageSets" / "Main"
    main.mkdir(parents=True, exist_ok=True)
    (main / "car_train.txt").write_text("".join(f"{i}  1\n" for i in voc_train))
    (main / "car_val.txt").write_text("".join(f"{i} -1\n" for i in voc_val))
    sets = root / "Image_sets"
    sets.mkdir(parents=True, exist_ok=True)
    (sets / "car_imagenet_train.txt").write_text("".join(f"{i}\n" for i in imagenet_train))
    (sets / "car_imagenet_val.txt").write_text("".join(f"{i}\n" for i in imagenet_val))


def make_tree(root: Path, n_val=30, n_train=40, seed=0) -> Path:
    """A tree with random clean objects plus one object for each filter."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    val, train = [], []
    for k in range(n_val):
        name = f"2009_{k:06d}"
        write_image_record(root, "pascal", name, [obj(rng.uniform(0, 360), rng.uniform(-20, 60), rng.uniform(-30, 30))], seed=k)
        val.append(name)
    for k in range(n_train):
        name = f"2010_{k:06d}"
        write_image_record(root, "pascal", name, [obj(rng.uniform(0, 360), rng.uniform(-20, 60), rng.uniform(-30, 30))], seed=k)
        train.append(name)
    # one image with every filter case, in val
    write_image_record(root, "pascal", "2011_filters", [
        obj(10, 5, 0, truncated=1),           # 0 dropped at test: truncated
        obj(20, 5, 0, occluded=1),            # 1 dropped at test: occluded
        obj(30, 5, 0, keypoints=False),       # 2 dropped at test: no keypoints
        obj(40, 5, 0, cls="bus"),             # 3 other class
        obj(0, 0, 0),                         # 4 unannotated
        obj(50, 5, 3, distance=0.0, coarse=(55, 15)),  # 5 kept, coarse fallback (distance 0)
        obj(60, 5, 3, fine=False, coarse=(65, 25)),    # 6 kept, coarse fallback (no fine fields)
        obj(70, 5, 3, difficult=1),           # 7 kept at test (difficult only filtered in train)
    ])
    # one train image with the train-only filters
    write_image_record(root, "pascal", "2012_trainfilters", [
        obj(10, 5, 0, difficult=1),   # 0 dropped in train: difficult
        obj(20, 90, 0),               # 1 dropped in train: elevation 90
        obj(30, 5, 0, truncated=1),   # 2 kept in train (truncation is a test filter)
    ])
    # a VOC val id listed in the train list too: must not appear in train
    write_lists(root, voc_train=train + ["2012_trainfilters", val[0]], voc_val=val + ["2011_filters", "2013_nocar"],
                imagenet_train=[], imagenet_val=[])
    for k in range(6):
        write_image_record(root, "imagenet", f"n02814533_{k}", [obj(rng.uniform(0, 360), rng.uniform(-20, 60), 0)], seed=k)
    (root / "Image_sets" / "car_imagenet_val.txt").write_text("".join(f"n02814533_{k}\n" for k in range(3)))
    (root / "Image_sets" / "car_imagenet_train.txt").write_text("".join(f"n02814533_{k}\n" for k in range(3, 6)))
    return root
