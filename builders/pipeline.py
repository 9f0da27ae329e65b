"""One clip, top to bottom: frames → masks → crops → SfM (child process) → QA → a result folder.

``process_clip`` writes ``<work>/<clip_id>/`` with ``crops/`` (training JPEGs), ``sfm_images/``
and ``sfm_masks/`` (masked crops at the object's source resolution, for COLMAP), ``sfm/`` (database, model) and, last,
``result.json``: the clip's status (ok / failed / rejected) with its reason, per-frame records
(frame_index, crop file, K, bbox, R_sfm, and R_gt for synthetic clips), drop reasons, the clip's
camera (given or refined, see :mod:`builders.intrinsics`), SfM and QA statistics and, where ground
truth exists, the pairwise relative-rotation error. A crop's K is ``T @ K_source`` with the source
camera SfM used (refined when it was not given).
A clip with a ``result.json`` is finished and is not redone when a build resumes.
"""

from __future__ import annotations

import json
import shutil
import time
import traceback
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
from PIL import Image

from acciturn_data import so3
from acciturn_data.atomic import write_atomic
from acciturn_data.config import from_dict

from . import segment
from .clips import IMAGE_SUFFIXES, Clip, iter_frames
from .crops import crop_transform, drop_reason, make_crop
from .intrinsics import SourceCamera, image_focal_35mm, source_camera, video_focal_35mm
from .qa import CameraFit, QAOptions, judge, motion_matrix
from .sfm import SfmJob, SfmOptions, run_sfm_isolated


@dataclass
class BuildConfig:
    segmenter: str = "static-background"
    crop_size: int = 256
    crop_margin: float = 0.1
    min_side: int = 24
    min_frames: int = 8
    focal_prior_fov_deg: Optional[float] = None  # the recipe's prior for clips without intrinsics
    camera_distortion: bool = False  # refine one radial distortion term for unknown cameras
    sfm_mask_erode_px: int = 4  # keep SfM features this far inside the silhouette (pixels of a crop_size crop)
    # SfM crops keep the object's source resolution (never below crop_size, never above this long side)
    sfm_max_side: int = 1600
    sfm: SfmOptions = field(default_factory=SfmOptions)
    qa: QAOptions = field(default_factory=QAOptions)
    jpeg_quality: int = 95

    @classmethod
    def from_dict(cls, d: Dict[str, Any], where: str = "config") -> "BuildConfig":
        """A recipe's ``config`` object, every key and value type checked (with the nested
        ``sfm`` and ``qa`` objects) by :func:`acciturn_data.config.from_dict`: a misspelt or
        mistyped key raises :class:`~acciturn_data.errors.ConfigError` naming ``where`` and the
        dotted key (``config.sfm.overlapp: unknown key; did you mean 'overlap'?``)."""
        return from_dict(cls, d, where)


def _segment(clip: Clip, frames, names, cfg: BuildConfig):
    kind = clip.segmenter or cfg.segmenter
    src = Path(clip.path)
    if kind == "static-background":
        plate = src / "background.png" if src.is_dir() and (src / "background.png").exists() else None
        if plate is None and src.is_dir() and (src.parent / "background.png").exists():
            plate = src.parent / "background.png"
        return segment.static_background(frames, Image.open(plate).convert("RGB") if plate else None)
    if kind == "given":
        mask_dir = Path(clip.extra.get("mask_dir") or (src.parent / "masks"))
        return segment.given_masks([mask_dir / (Path(n).stem + ".png") for n in names], sizes=[f.size for f in frames])
    if kind == "none":
        return segment.no_segmentation(frames)
    if kind == "maskrcnn":
        return segment.maskrcnn(frames, clip.category, clip.extra.get("maskrcnn_weights"))
    raise ValueError(f"unknown segmenter {kind!r}")


def _ground_truth(clip: Clip) -> Optional[Dict[str, np.ndarray]]:
    """Per source file name, R_gt from a synthetic clip's meta.json (beside or above the frames)."""
    src = Path(clip.path)
    for meta in (src / "meta.json", src.parent / "meta.json"):
        if meta.is_file():
            m = json.loads(meta.read_text())
            return {name: np.asarray(R) for name, R in zip(m["frames"], m["R_gt"])}
    return None


def _clip_camera(clip: Clip, frame_size: tuple, cfg: BuildConfig) -> SourceCamera:
    """The clip's source camera: given intrinsics, or a prior (clip list, recipe, video metadata, default)."""
    def number(key: str) -> Optional[float]:
        value = clip.extra.get(key)
        if value in (None, ""):
            return None
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ValueError(f"clip {clip.clip_id}: {key} must be a number, got {value!r}") from None

    src = Path(clip.path)
    meta_focal = None
    if clip.K() is None and src.is_file():
        meta_focal = video_focal_35mm(str(src))
    elif clip.K() is None and src.is_dir():
        photos = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        meta_focal = image_focal_35mm(str(photos[0])) if photos else None
    return source_camera(*frame_size, fx=clip.fx, fy=clip.fy, cx=clip.cx, cy=clip.cy, fov_deg=number("fov_deg"),
                         focal_px=number("focal_px"), recipe_fov_deg=cfg.focal_prior_fov_deg, focal_35mm=meta_focal,
                         distortion=cfg.camera_distortion)


def sfm_mask(mask: Image.Image, erode_px: int) -> Image.Image:
    """The crop's mask shrunk by ``erode_px``: features on the silhouette are not fixed points of
    the object (the contour slides over the surface as it turns) and bias the focal length."""
    if erode_px <= 0:
        return mask
    from PIL import ImageFilter

    return mask.filter(ImageFilter.MinFilter(2 * erode_px + 1))


def sfm_crop_side(boxes_xyxy, cfg: BuildConfig) -> int:
    """Side (pixels) of the crops SfM sees, one for the clip (COLMAP's one camera needs one image
    size): the median crop box at the source's own resolution, so that geometry is not measured
    at the training crops' scale, but at least ``crop_size`` (a small object is enlarged as for
    training: SIFT finds more on it) and at most ``sfm_max_side``."""
    side = float(np.median([b[2] - b[0] for b in boxes_xyxy]))
    return int(min(cfg.sfm_max_side, max(cfg.crop_size, round(side))))


def _write_result(folder: Path, result: Dict[str, Any]) -> Dict[str, Any]:
    write_atomic(folder / "result.json", json.dumps(result, indent=1))
    return result


def process_clip(clip: Clip, work_root: "str | Path", cfg: BuildConfig) -> Dict[str, Any]:
    """Run the clip through every per-clip stage; never raises for a bad clip (the failure is
    recorded in the result with its reason)."""
    folder = Path(work_root) / clip.clip_id
    if (folder / "result.json").exists():
        return json.loads((folder / "result.json").read_text())
    if folder.exists():
        shutil.rmtree(folder)  # an unfinished earlier attempt: start the clip over
    folder.mkdir(parents=True)
    base = {"clip_id": clip.clip_id, "category": clip.category, "split": clip.split, "source_url": clip.source_url,
            "license": clip.license, "frames": [], "timings_s": {}}
    t0 = time.perf_counter()
    try:
        loaded = list(iter_frames(clip))
        base["num_source_frames"] = len(loaded)
        if len(loaded) < cfg.min_frames:
            return _write_result(folder, dict(base, status="failed", reason=f"too few frames ({len(loaded)} < {cfg.min_frames})"))
        indices, frames, names = zip(*loaded)
        sizes = {f.size for f in frames}
        if len(sizes) > 1:
            return _write_result(folder, dict(base, status="failed", reason=f"frames of different sizes {sorted(sizes)}"))
        camera = _clip_camera(clip, frames[0].size, cfg)
        base["intrinsics_estimated"] = not camera.given
        masks = _segment(clip, frames, names, cfg)
        base["timings_s"]["load_segment"] = time.perf_counter() - t0
        gt = _ground_truth(clip)
        dropped: Counter = Counter()
        for sub in ("crops", "sfm_images", "sfm_masks"):
            (folder / sub).mkdir()
        kept, usable = [], []
        for idx, frame, name, mask in zip(indices, frames, names, masks):
            reason = drop_reason(mask, cfg.min_side)
            if reason:
                dropped[reason] += 1
                continue
            crop = make_crop(frame, mask, None, cfg.crop_size, cfg.crop_margin)
            stem = f"{idx:06d}"
            crop.image.save(folder / "crops" / f"{stem}.jpg", quality=cfg.jpeg_quality)
            crop.mask.save(folder / "crops" / f"{stem}.mask.png")
            rec = {"frame_index": int(idx), "name": f"{stem}.png", "bbox_xyxy": list(crop.bbox_xyxy),
                   "R_gt": gt[name].tolist() if gt is not None and name in gt else None}
            kept.append(rec)
            usable.append((frame, mask, crop))
        base["dropped"] = dict(dropped)
        if len(kept) < cfg.min_frames:
            return _write_result(folder, dict(base, status="failed",
                                              reason=f"too few usable frames ({len(kept)}; dropped {dict(dropped)})"))
        side = sfm_crop_side([r["bbox_xyxy"] for r in kept], cfg)
        for rec, (frame, mask, crop) in zip(kept, usable):
            geo = crop if side == cfg.crop_size else make_crop(frame, mask, None, side, cfg.crop_margin)
            geo.masked.save(folder / "sfm_images" / rec["name"])
            sfm_mask(geo.mask, round(cfg.sfm_mask_erode_px * side / cfg.crop_size)).save(
                folder / "sfm_masks" / f"{rec['name']}.png")
        del usable
        base["timings_s"]["crops"] = time.perf_counter() - t0 - base["timings_s"]["load_segment"]
        T = {r["name"]: crop_transform(r["bbox_xyxy"], cfg.crop_size) for r in kept}  # source → crop pixels
        to_source = {r["name"]: (side / (r["bbox_xyxy"][2] - r["bbox_xyxy"][0]), r["bbox_xyxy"][0],
                                 r["bbox_xyxy"][1]) for r in kept}  # SfM crop → source pixels
        # QA counts steps in the frames as sampled: with a stride or max_frames the source frame
        # numbers of neighbours differ by more than QA's largest judged gap
        position = {int(idx): k for k, idx in enumerate(indices)}
        sfm = run_sfm_isolated(SfmJob(folder / "sfm_images", [r["name"] for r in kept], camera, folder / "sfm", cfg.sfm,
                                      folder / "sfm_masks", to_source, cfg.qa,
                                      [position[r["frame_index"]] for r in kept]))
        base["sfm"] = {k: v for k, v in asdict(sfm).items() if k not in ("R", "camera", "motion_px")}
        base["camera"] = sfm.camera or camera.to_dict()
        base["timings_s"]["sfm"] = sum(sfm.timings_s.values())
        if not sfm.ok:
            return _write_result(folder, dict(base, status="failed", reason=sfm.reason))
        K_source = np.asarray(sfm.camera["K"])
        registered = [r for r in kept if r["name"] in sfm.R]
        for r in registered:
            r["K"] = (T[r["name"]] @ K_source).tolist()
            r["R_sfm"] = sfm.R[r["name"]]
        unregistered = len(kept) - len(registered)
        base["frames_unregistered"] = unregistered
        if unregistered:  # a partial clip ships only its registered frames (when QA passes them)
            base["dropped"]["not registered by SfM"] = unregistered
        verdict = judge(np.asarray([r["R_sfm"] for r in registered]),
                        np.asarray([position[r["frame_index"]] for r in registered]),
                        len(kept), sfm.mean_reproj_error_px, cfg.qa, CameraFit.from_record(sfm.camera),
                        motion_matrix([sfm.motion_px.get(r["name"]) for r in registered]))
        registered = [r for r, ok in zip(registered, verdict.keep) if ok]
        base["frames_inconsistent"] = verdict.frames_inconsistent
        if verdict.frames_inconsistent:  # ... and only the largest run of poses that hang together
            base["dropped"]["separated by a rotation break"] = verdict.frames_inconsistent
        R = np.asarray([r["R_sfm"] for r in registered])
        reason = verdict.reason
        base["qa"] = verdict.stats
        if registered and all(r["R_gt"] is not None for r in registered):
            err = so3.pairwise_relative_errors_deg(R, np.asarray([r["R_gt"] for r in registered]))
            base["gt_error_deg"] = {"median": float(np.median(err)), "p90": float(np.percentile(err, 90)),
                                    "registered_share": len(registered) / len(kept)}  # judged: registered, in the run kept
        base["frames"] = registered
        if reason:
            return _write_result(folder, dict(base, status="rejected", reason=reason))
        return _write_result(folder, dict(base, status="ok", reason=None))
    except Exception as exc:  # one bad clip must not stop the build
        (folder / "traceback.txt").write_text(traceback.format_exc())
        return _write_result(folder, dict(base, status="failed", reason=f"{type(exc).__name__}: {exc}"))
