"""Fixture releases for tests (ours and users'): ``make_release(path, videos=..., frames=...)``.

Each clip is a turntable: camera-from-object rotations ``R_gt_i = euler(a0 + i·step, e, 0)``;
the SfM rotations carry a random right-multiplied world frame ``S`` per clip
(``R_sfm_i = R_gt_i @ S``), and calibration is run for real with :func:`so3.calibrate`
against simulated stage-1 predictions ``R_gt_i @ N_i``, whose noise angle grows across clips
so calibration errors spread over roughly 0-30°. Images are small JPEG drawings of the
object's axes as seen under ``R_gt``, so they change with the pose.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from PIL import Image, ImageDraw

from . import so3
from .writer import FrameSample, VideoEntry, write_release

_SPLIT_CYCLE = ("train", "train", "train", "val", "test")


def texture(size: int, rng: np.random.Generator) -> Image.Image:
    """A photo-like background: smooth random colour field plus fine grain (JPEG sizes and
    decode times close to real crops)."""
    coarse = rng.integers(0, 256, size=(8, 8, 3), dtype=np.uint8)
    img = np.asarray(Image.fromarray(coarse).resize((size, size), Image.BICUBIC), dtype=np.int16)
    img = img + rng.normal(scale=18, size=img.shape)
    return Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))


def render_axes(
    R: np.ndarray, size: int = 64, rng: Optional[np.random.Generator] = None, textured: bool = False
) -> Image.Image:
    """A drawing of the object's x/y/z axes (red/green/blue) under camera-from-object ``R``,
    on a dark or (``textured``, needs ``rng``) photo-like background."""
    img = texture(size, rng) if textured and rng is not None else Image.new("RGB", (size, size), (20, 20, 20))
    draw = ImageDraw.Draw(img)
    c, f = size / 2, size * 0.35
    for axis, colour in zip(np.eye(3), [(230, 40, 40), (40, 220, 40), (60, 90, 240)]):
        p = R @ axis
        draw.line([(c, c), (c + f * p[0], c + f * p[1])], fill=colour, width=max(2, size // 20))
    if rng is not None:
        noise = rng.integers(0, 12, size=(size, size, 3), dtype=np.uint8)
        img = Image.fromarray(np.clip(np.asarray(img, dtype=np.int16) + noise, 0, 255).astype(np.uint8))
    return img


def _jpeg(img: Image.Image, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _png(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def noise_rotations(n: int, angle_deg: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``n`` rotations about random axes by the given angles (degrees), ``(n, 3, 3)``."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return so3.matrix_from_axis_angle(axes * np.radians(np.asarray(angle_deg, dtype=np.float64))[:, None])


def make_release(
    path: os.PathLike,
    videos: int = 6,
    frames: int = 12,
    seed: int = 0,
    *,
    image_size: int = 64,
    textured: bool = False,
    categories: Sequence[str] = ("car",),
    splits: Optional[Sequence[str]] = None,
    calibrated: bool = True,
    masks: bool = True,
    failed_videos: int = 0,
    max_noise_deg: float = 30.0,
    shard_target_bytes: int = 64 * 1024,
    name: str = "acciturn-fixture",
    version: str = "0.0.1",
) -> Path:
    """Write a schema-valid synthetic release to ``path`` and return the path.

    ``splits`` gives each clip's split (default cycles train, train, train, val, test);
    ``failed_videos`` extra clips are recorded as failed with a reason and no samples;
    ``textured`` draws on photo-like backgrounds (for benchmarks).
    Deterministic for the same arguments.
    """
    rng = np.random.default_rng(seed)
    entries = []
    for v in range(videos):
        vid = f"clip{v:04d}"
        split = splits[v] if splits is not None else _SPLIT_CYCLE[v % len(_SPLIT_CYCLE)]
        az0, step = rng.uniform(-180, 180), rng.uniform(3, 30)
        elev = rng.uniform(-10, 40)
        az = so3.wrap_deg(az0 + step * np.arange(frames))
        R_gt = so3.euler_to_matrix(az, np.full(frames, elev), np.zeros(frames), degrees=True)
        S = so3.random_rotations(1, rng)[0]
        R_sfm = R_gt @ S
        level = max_noise_deg * v / max(videos - 1, 1)
        R_pred = R_gt @ noise_rotations(frames, level * rng.uniform(0.5, 1.5, frames), rng)
        delta, err = so3.calibrate(R_sfm, R_pred) if calibrated else (None, None)
        K = np.array([[image_size * 1.2, 0, image_size / 2], [0, image_size * 1.2, image_size / 2], [0, 0, 1]])
        samples = []
        for i in range(frames):
            img = render_axes(R_gt[i], image_size, rng, textured)
            mask = Image.fromarray(((np.asarray(img).max(axis=2) > 40) * 255).astype(np.uint8)) if masks else None
            samples.append(
                FrameSample(
                    frame_index=2 * i,
                    jpeg=_jpeg(img),
                    R_sfm=R_sfm[i],
                    mask_png=_png(mask) if mask is not None else None,
                    R_gt=R_gt[i],
                    K=K,
                    bbox_xyxy=[10.0 * i, 5.0, 10.0 * i + 100.0, 105.0],
                )
            )
        entries.append(
            VideoEntry(
                video_id=vid,
                split=split,
                category=categories[v % len(categories)],
                frames=samples,
                source_url=f"synthetic://fixture/{vid}",
                license="CC0-1.0",
                num_source_frames=2 * frames,
                sfm_registered=frames,
                sfm_num_points3d=100 * frames,
                sfm_mean_reproj_error_px=0.5,
                delta_R=delta,
                cali_err_deg=err,
            )
        )
    for f in range(failed_videos):
        entries.append(
            VideoEntry(
                video_id=f"failed{f:04d}",
                split="train",
                category=categories[0],
                status="failed",
                failure_reason="no SfM model: fewer than 3 frames registered",
                num_source_frames=frames,
            )
        )
    config = {"generator": "acciturn_data.testing.make_release", "videos": videos, "frames": frames, "seed": seed,
              "image_size": image_size, "calibrated": calibrated, "max_noise_deg": max_noise_deg}
    return write_release(path, entries, name=name, version=version, build_config=config,
                         license="CC0-1.0", shard_target_bytes=shard_target_bytes, overwrite=True)
