"""Clips that look like the ones self-calibrating SfM gets wrong on real photo turntables, with
ground truth, written by one seeded generator (``write_hard_cases``).

* ``bottle``, ``mug``, ``ball``: low-texture, near-symmetric everyday objects
  (:mod:`builders.household`) on a plain backdrop;
* ``small_car``: a textured procedural car in 128-pixel frames;
* ``blurred_car``: a textured car whose frames from 55% of the turn on are blurred: SfM registers
  only the sharp part, which is right (a partial clip that should ship);
* ``stopping_car``: the same car standing still for a quarter of the clip's frames at 40% of
  its turn (a car yielding at a roundabout): a stop is no break, and the clip ships whole;
* ``cropped_duck`` / ``cropped_bottle``: every view cropped to the object and resized to one size,
  as in cropped photo sets or digital zoom: each view has its own intrinsics (focal and principal
  point), which no one-camera model fits exactly.

Each clip folder follows :func:`builders.synthetic.render_clip` (``frames/``, ``masks/``,
``meta.json`` with ``R_gt`` camera-from-object per frame, and ``K`` per frame as ``K_per_view``
for cropped clips). ``clips.csv`` lists the clips without intrinsics, as a web video has none.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
from PIL import Image

from acciturn_data.atomic import write_atomic

from .synthetic import SyntheticClipSpec, render_clip

BACKDROP = "plain:92,92,96"


@dataclass
class HardCase:
    """One clip of the set: a render, optionally cropped per view to ``crop_size``."""

    spec: SyntheticClipSpec
    crop_size: Optional[int] = None
    crop_margin: float = 0.15
    blur_from: Optional[float] = None  # frames from this share of the clip on are blurred (radius blur_px)
    blur_px: float = 6.0
    stop_at: Optional[float] = None  # the object stands still for stop_frames frames from this share of the turn on
    stop_frames: int = 0


def default_cases(frames: int = 60, deg_per_frame: float = 6.0) -> List[HardCase]:
    """The set used by the tests and ``benchmarks/bench_sfm.py`` (one full turn by default)."""
    common = dict(frames=frames, deg_per_frame=deg_per_frame, elevation=20.0, seed=3, background=BACKDROP)
    return [
        HardCase(SyntheticClipSpec("bottle", mesh="bottle:1", texture="instance", image_size=256, distance=1.9, **common)),
        HardCase(SyntheticClipSpec("mug", mesh="mug:2", texture="instance", image_size=256, distance=1.6, **common)),
        HardCase(SyntheticClipSpec("ball", mesh="ball:3", texture="instance", image_size=256, distance=2.0, **common)),
        HardCase(SyntheticClipSpec("small_car", mesh="car:5", texture="instance", image_size=128, **common)),
        HardCase(SyntheticClipSpec("cropped_duck", mesh="duck", texture="photo:astronaut", image_size=384,
                                   wobble=3.0, **common), crop_size=192),
        HardCase(SyntheticClipSpec("cropped_bottle", mesh="bottle:4", texture="instance", image_size=384,
                                   distance=2.2, **common), crop_size=160),
        HardCase(SyntheticClipSpec("blurred_car", mesh="car:8", texture="instance", image_size=256, **common),
                 blur_from=0.55),
        HardCase(SyntheticClipSpec("stopping_car", mesh="car:8", texture="instance", image_size=256, **common),
                 stop_at=0.4, stop_frames=frames // 4),
    ]


def crop_views(src: Path, out: Path, size: int, margin: float = 0.15) -> Path:
    """Crop every view of the clip at ``src`` to a square around its mask (``margin`` of the box
    side on each side) and resize it to ``size``; ``meta.json`` gets ``K_per_view`` (the crop
    transform applied to the render's K). Rotations are unchanged: a crop does not turn the camera."""
    meta = json.loads((src / "meta.json").read_text())
    K = np.asarray(meta["K"])
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    Ks = []
    for name in meta["frames"]:
        stem = Path(name).stem
        frame = Image.open(src / "frames" / name).convert("RGB")
        mask = Image.open(src / "masks" / f"{stem}.png").convert("L")
        ys, xs = np.nonzero(np.asarray(mask) > 0)
        cx, cy = (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2
        side = max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()) * (1 + 2 * margin)
        box = (cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2)
        s = size / side
        frame.resize((size, size), Image.BICUBIC, box=box).save(out / "frames" / name, quality=95)
        mask.resize((size, size), Image.NEAREST, box=box).save(out / "masks" / f"{stem}.png")
        T = np.array([[s, 0, -s * box[0]], [0, s, -s * box[1]], [0, 0, 1.0]])
        Ks.append((T @ K).tolist())
    meta = dict(meta, K_per_view=Ks, crop={"size": size, "margin": margin})
    write_atomic(out / "meta.json", json.dumps(meta))
    return out


def blur_views(clip: Path, share: float, radius_px: float) -> None:
    """Blur the frames of the clip at ``clip`` from ``share`` of it on (Gaussian, ``radius_px``),
    in place: motion blur or defocus over part of a clip, which SfM cannot register, while the
    sharp part is right."""
    from PIL import ImageFilter

    names = json.loads((clip / "meta.json").read_text())["frames"]
    for name in names[int(round(share * len(names))):]:
        path = clip / "frames" / name
        Image.open(path).filter(ImageFilter.GaussianBlur(radius_px)).save(path, quality=95)


def stop_views(clip: Path, share: float, frames: int, noise: float = 2.0, seed: int = 0) -> None:
    """Hold the clip at ``clip`` still for ``frames`` more frames at ``share`` of it, in place:
    the frame there (and its mask and pose) is repeated, each copy with its own sensor noise
    (Gaussian, ``noise`` grey levels), as a car yielding at a roundabout or a plane at a holding
    point fills a fixed camera's frames; the frames after it are renumbered."""
    meta = json.loads((clip / "meta.json").read_text())
    names = meta["frames"]
    at = int(round(share * (len(names) - 1)))
    source = list(range(at + 1)) + [at] * frames + list(range(at + 1, len(names)))
    rng = np.random.default_rng(seed)
    jpegs = [(clip / "frames" / n).read_bytes() for n in names]
    masks = [(clip / "masks" / f"{Path(n).stem}.png").read_bytes() for n in names]
    out = [f"{i:06d}.jpg" for i in range(len(source))]
    for i, j in enumerate(source):
        if at < i <= at + frames:  # a held frame: the same view, the sensor's own noise
            pixels = np.asarray(Image.open(io.BytesIO(jpegs[j])).convert("RGB"), dtype=np.float32)
            pixels += rng.normal(0.0, noise, pixels.shape)
            Image.fromarray(np.clip(pixels, 0, 255).astype(np.uint8)).save(clip / "frames" / out[i], quality=95)
        else:
            (clip / "frames" / out[i]).write_bytes(jpegs[j])
        (clip / "masks" / f"{Path(out[i]).stem}.png").write_bytes(masks[j])
    meta.update(frames=out, R_gt=[meta["R_gt"][j] for j in source], t_gt=[meta["t_gt"][j] for j in source],
                stop={"at": at, "frames": frames})
    write_atomic(clip / "meta.json", json.dumps(meta))


def write_hard_cases(root: "str | Path", cases: Optional[List[HardCase]] = None) -> Path:
    """Render (or reuse) every case under ``root`` and write ``root/clips.csv`` (no intrinsics);
    returns the clip list's path."""
    root = Path(root)
    rows: List[Dict[str, str]] = []
    for case in cases or default_cases():
        cid = case.spec.clip_id
        folder = root / cid
        if not (folder / "meta.json").exists():
            if case.crop_size is None:
                render_clip(case.spec, folder.with_name(f"{cid}.tmp"))
                if case.blur_from is not None:
                    blur_views(folder.with_name(f"{cid}.tmp"), case.blur_from, case.blur_px)
                if case.stop_at is not None:
                    stop_views(folder.with_name(f"{cid}.tmp"), case.stop_at, case.stop_frames)
                folder.with_name(f"{cid}.tmp").rename(folder)
            else:
                full = root / f"{cid}.full"
                if not (full / "meta.json").exists():
                    render_clip(case.spec, full)
                crop_views(full, folder, case.crop_size, case.crop_margin)
                shutil.rmtree(full)
        rows.append({"clip_id": cid, "path": str(folder / "frames"), "category": case.spec.category})
    clips = root / "clips.csv"
    with clips.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["clip_id", "path", "category"])
        w.writeheader()
        w.writerows(rows)
    return clips
