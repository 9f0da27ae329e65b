"""``python -m builders.heldout --out DIR``: write the ``synthetic-cars-heldout`` benchmark.

Single rendered images of procedural instances that no training recipe uses (instance seeds
``HELDOUT_TEST_BASE + k`` for the test images and ``HELDOUT_CALIBRATION_BASE + k`` for the
calibration images, see :mod:`builders.synthetic_cars`), one view per instance by default.
Each view: azimuth uniform in [-180°, 180°), elevation uniform in [0°, 35°], in-plane rotation
uniform in [-10°, 10°] (PASCAL3D+ viewpoint, ``so3.euler_to_matrix``); the object's origin on
the optical axis (so a crop's viewing direction is the rotation's), its bounding sphere
filling 55-85% of the image; light from a random direction in front of and above the camera;
a random crop of a bundled photo behind it; noise, blur (half the images) and JPEG quality
80-95.

Folder layout::

    benchmark.json        name, version, settings, counts, sha256 of the two lists
    test.jsonl            one row per scored image
    calibration.jsonl     one row per calibration image (only for aligning a model's frame)
    images/<id>.jpg       the full image (RGB)
    images/<id>.mask.png  the object mask (255 = object)

A row: ``image_id``, ``file``, ``mask``, ``sha256`` (of the JPEG), ``bbox_xyxy`` (the tight box
of the mask, integer pixel edges, origin at the top-left corner), ``R`` (camera-from-object,
OpenCV axes, object frame of docs/conventions.md), ``azimuth``/``elevation``/``inplane``
(degrees), ``category``, ``instance`` (``car:<seed>``), ``distance`` (scene units) and ``K``.
The model's input is the box crop (``acciturn_data.eval.benchmarks``). The same arguments give
the same files.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
from PIL import Image, ImageFilter

from acciturn_data import so3
from acciturn_data.atomic import write_atomic
from acciturn_data.hashing import sha256_bytes
from acciturn_data.outputs import OutputError
from acciturn_data.progress import bar as progress_bar

from . import procedural
from .synthetic import intrinsics, render_views
from .synthetic_cars import HELDOUT_CALIBRATION_BASE, HELDOUT_TEST_BASE

NAME = "synthetic-cars-heldout"
VERSION = 1
OUR_FILES = ("benchmark.json", "test.jsonl", "calibration.jsonl", "images")


def _view_rows(split: str, base: int, n_images: int, views: int, category: str, size: int, fov_deg: float, seed: int,
               images: Path) -> List[Dict[str, Any]]:
    rng = np.random.default_rng([int(seed), 21, 0 if split == "test" else 1])
    K = intrinsics(size, fov_deg)
    rows: List[Dict[str, Any]] = []
    n_instances = -(-n_images // views)
    bar = progress_bar(total=n_images, desc=f"rendering {split}", unit="image")
    for k in range(n_instances):
        inst_seed = base + k
        nv = min(views, n_images - len(rows))
        a, e, t = rng.uniform(-180, 180, nv), rng.uniform(0, 35, nv), rng.uniform(-10, 10, nv)
        R = so3.euler_to_matrix(a, e, t, degrees=True)
        radius = float(np.linalg.norm(procedural.make(category, inst_seed, with_textures=False).half_extents))
        fill = rng.uniform(0.55, 0.85, nv)
        dist = 2 * K[0, 0] * radius / (fill * size)
        light = np.stack([rng.uniform(-1, 1, nv), rng.uniform(-1.5, -0.3, nv), rng.uniform(-1.5, -0.3, nv)], -1)
        renders = render_views(f"{category}:{inst_seed}", "instance", R, dist, size, fov_deg, light)
        for v, (rgb, mask) in enumerate(renders):
            image_id = f"{category}-{inst_seed}-{v}"
            bg = procedural.photo_patch(rng, size, min_share=0.5).astype(np.float32)
            img = np.where(mask[..., None], rgb, bg) + rng.normal(scale=rng.uniform(0, 4), size=bg.shape)
            frame = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))
            if rng.random() < 0.5:
                frame = frame.filter(ImageFilter.GaussianBlur(rng.uniform(0.2, 0.8)))
            buf = io.BytesIO()
            frame.save(buf, format="JPEG", quality=int(rng.integers(80, 96)))
            (images / f"{image_id}.jpg").write_bytes(buf.getvalue())
            Image.fromarray(mask.astype(np.uint8) * 255).save(images / f"{image_id}.mask.png")
            ys, xs = np.nonzero(mask)
            if not len(xs):
                raise RuntimeError(f"{image_id}: the object is not in the image")
            bbox = [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]
            rows.append({"image_id": image_id, "file": f"images/{image_id}.jpg", "mask": f"images/{image_id}.mask.png",
                         "sha256": sha256_bytes(buf.getvalue()), "bbox_xyxy": bbox, "R": R[v].tolist(),
                         "azimuth": float(a[v]), "elevation": float(e[v]), "inplane": float(t[v]), "category": category,
                         "instance": f"{category}:{inst_seed}", "distance": float(dist[v]), "K": K.tolist()})
            bar.update(1)
    bar.close()
    return rows


def _check_out(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    entries = sorted(p.name for p in out.iterdir())
    if not entries:
        return
    try:
        meta = json.loads((out / "benchmark.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        meta = None
    if not isinstance(meta, dict) or meta.get("benchmark") != NAME:
        raise OutputError(f"{out}: is not empty and not a {NAME} folder; refusing to write there")
    foreign = [n for n in entries if n not in OUR_FILES]
    if foreign:
        raise OutputError(f"{out}: holds {foreign[0]}, which the benchmark builder does not write; refusing to replace it")
    if not overwrite:
        raise OutputError(f"{out}: already holds a {NAME} benchmark; pass --overwrite to replace it")


def write_heldout(out: "str | Path", n_test: int = 300, n_calibration: int = 100, *, image_size: int = 256,
                  fov_deg: float = 40.0, seed: int = 0, views_per_instance: int = 1, category: str = "car",
                  overwrite: bool = False) -> Path:
    """Write the benchmark folder (see the module docstring) and return it. ``out`` must be new,
    empty, or (with ``overwrite``) a folder this function wrote; it is replaced as a whole."""
    if n_test < 1 or n_calibration < 1 or views_per_instance < 1:
        raise ValueError("n_test, n_calibration and views_per_instance must be at least 1")
    if category not in procedural.CATEGORIES:
        raise ValueError(f"category {category!r}: use one of {', '.join(procedural.CATEGORIES)}")
    if n_test > HELDOUT_CALIBRATION_BASE - HELDOUT_TEST_BASE:
        raise ValueError(f"n_test must be at most {HELDOUT_CALIBRATION_BASE - HELDOUT_TEST_BASE}")
    out = Path(out)
    _check_out(out, overwrite)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)  # our own unfinished attempt (the name is ours)
    (tmp / "images").mkdir(parents=True)
    files: Dict[str, str] = {}
    counts: Dict[str, int] = {}
    for split, base, n in (("test", HELDOUT_TEST_BASE, n_test), ("calibration", HELDOUT_CALIBRATION_BASE, n_calibration)):
        rows = _view_rows(split, base, n, views_per_instance, category, image_size, fov_deg, seed, tmp / "images")
        data = "".join(json.dumps(r) + "\n" for r in rows).encode()
        write_atomic(tmp / f"{split}.jsonl", data)
        files[f"{split}.jsonl"] = sha256_bytes(data)
        counts[split] = len(rows)
    meta = {"benchmark": NAME, "version": VERSION, "category": category, "counts": counts, "files": files,
            "settings": {"image_size": image_size, "fov_deg": fov_deg, "seed": seed, "views_per_instance": views_per_instance,
                         "azimuth_deg": [-180, 180], "elevation_deg": [0, 35], "inplane_deg": [-10, 10],
                         "test_instance_seeds": [HELDOUT_TEST_BASE, HELDOUT_TEST_BASE + -(-n_test // views_per_instance)],
                         "calibration_instance_seeds": [HELDOUT_CALIBRATION_BASE,
                                                        HELDOUT_CALIBRATION_BASE + -(-n_calibration // views_per_instance)]},
            "convention": "R is camera-from-object (X_cam = R @ X_obj), OpenCV camera axes; object frame x forward, y left, "
                          "z up (docs/conventions.md)"}
    write_atomic(tmp / "benchmark.json", json.dumps(meta, indent=1))
    if out.exists():
        shutil.rmtree(out)  # checked above: empty, or entirely ours
    tmp.rename(out)
    return out


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m builders.heldout", description=f"write the {NAME} benchmark folder")
    ap.add_argument("--out", required=True, help="folder to write (new, empty, or an earlier one with --overwrite)")
    ap.add_argument("--test", type=int, default=300, help="scored images (default 300)")
    ap.add_argument("--calibration", type=int, default=100, help="calibration images (default 100)")
    ap.add_argument("--size", type=int, default=256, help="image side in pixels (default 256)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views-per-instance", type=int, default=1)
    ap.add_argument("--category", default="car", choices=list(procedural.CATEGORIES))
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    try:
        out = write_heldout(args.out, args.test, args.calibration, image_size=args.size, seed=args.seed,
                            views_per_instance=args.views_per_instance, category=args.category, overwrite=args.overwrite)
    except (OutputError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    meta = json.loads((out / "benchmark.json").read_text())
    print(f"{NAME} v{VERSION}: {meta['counts']['test']} test + {meta['counts']['calibration']} calibration images in {out}\n"
          f"sha256 test.jsonl {meta['files']['test.jsonl']}\nsha256 calibration.jsonl {meta['files']['calibration.jsonl']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
