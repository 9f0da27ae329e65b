"""Mapping: the largest model of the clip, sequential matching first and exhaustive for short
clips that split, and restarts of an unknown focal length from other priors.

Focal lengths here are in work-frame pixels (:mod:`builders.sfm.frames`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Dict, List, NamedTuple, Optional, Sequence

import numpy as np

from ..intrinsics import RESTART_FOVS_DEG, SourceCamera, focal_from_fov, fov_from_focal
from ..qa import QAOptions
from .database import copy_database, largest_linked_set, set_focal, verified_pairs
from .features import Matcher
from .frames import WorkCamera
from .job import SfmOptions


def model_focal(model) -> float:
    """The model's focal length (the mean of fx and fy for a PINHOLE camera), work-frame pixels."""
    (cam,) = model.cameras.values()
    return float(cam.mean_focal_length())


def at_bound(focal_px: float, camera: SourceCamera, ratio_lo: float = 0.1, ratio_hi: float = 10.0) -> bool:
    """COLMAP drops cameras whose focal / max(width, height) leaves [0.1, 10]; near those it is pinned.
    ``focal_px`` and ``camera`` in the same frame (source or work)."""
    r = focal_px / max(camera.width, camera.height)
    return r <= ratio_lo * 1.05 or r >= ratio_hi / 1.05


def plausible(focal_px: float, camera: SourceCamera, qa: QAOptions) -> bool:
    """The focal's horizontal field of view lies in the range the build's QA accepts
    (``qa.min_fov_deg`` to ``qa.max_fov_deg``, or ``qa.max_fov_with_distortion_deg`` with a
    radial term), not at a bound (``focal_px`` and ``camera`` in the same frame). ``qa`` has no
    default: SfM judges its camera by the build's settings, never by silent defaults."""
    fov = fov_from_focal(camera.width, focal_px)
    top = qa.max_fov_with_distortion_deg if camera.distortion else qa.max_fov_deg
    return qa.min_fov_deg <= fov <= top and not at_bound(focal_px, camera)


class BudgetSpent(Exception):
    """Incremental mapping stopped at the clip's time budget."""


def map_once(db_path: Path, image_dir: Path, out: Path, opts: SfmOptions, refine_focal: bool, distortion: bool,
             deadline: float = math.inf, input_model=None, relaxed: bool = False):
    """The largest model from the database's current matches and camera (or None).

    ``deadline`` (a ``time.perf_counter()`` value) bounds incremental mapping; a mapping that
    reaches it raises :class:`BudgetSpent`. ``input_model``: continue from this model (written
    to ``out/input``) instead of starting anew; ``relaxed`` lowers the registration thresholds
    (half the inliers, a 15% inlier ratio, more trials) for images left out of it."""
    import pycolmap

    out.mkdir(parents=True, exist_ok=True)
    if opts.mapper == "global":
        gopts = pycolmap.GlobalPipelineOptions()
        gopts.num_threads = opts.num_threads
        gopts.random_seed = opts.seed
        ba = gopts.mapper.bundle_adjustment
        ba.refine_focal_length = refine_focal
        ba.refine_principal_point = False
        ba.refine_extra_params = distortion
        models = pycolmap.global_mapping(db_path, image_dir, out, options=gopts)
    else:
        mopts = pycolmap.IncrementalPipelineOptions()
        mopts.num_threads = opts.num_threads
        mopts.random_seed = opts.seed
        mopts.extract_colors = False  # the images are crops; the camera is the source frame's
        mopts.ba_refine_focal_length = refine_focal
        mopts.ba_refine_principal_point = False
        mopts.ba_refine_extra_params = distortion
        mopts.mapper.init_min_num_inliers = opts.init_min_num_inliers
        mopts.mapper.abs_pose_min_num_inliers = opts.abs_pose_min_num_inliers
        mopts.mapper.init_min_tri_angle = opts.init_min_tri_angle
        if relaxed:
            mopts.mapper.abs_pose_min_num_inliers = max(8, opts.abs_pose_min_num_inliers // 2)
            mopts.mapper.abs_pose_min_inlier_ratio = 0.15
            mopts.mapper.max_reg_trials = 6
            mopts.multiple_models = False
        allowed = deadline - time.perf_counter()
        if allowed <= 0:
            raise BudgetSpent("no time left for incremental mapping")
        if math.isfinite(allowed):
            mopts.max_runtime_seconds = max(1, int(allowed))
        inp = ""
        if input_model is not None:
            inp = out / "input"
            inp.mkdir(parents=True, exist_ok=True)
            input_model.write(str(inp))
        t0 = time.perf_counter()
        models = pycolmap.incremental_mapping(db_path, image_dir, out, options=mopts, input_path=str(inp))
        if math.isfinite(allowed) and time.perf_counter() - t0 >= max(1, int(allowed)) - 0.5:
            raise BudgetSpent(f"incremental mapping stopped after {time.perf_counter() - t0:.0f} s")
    if not models:
        return None
    return max(models.values(), key=lambda r: r.num_reg_images())


class Mapping(NamedTuple):
    """One matching's mapping: ``kind`` (sequential | exhaustive), its largest model (or None),
    that model's registered frames and the database's verified pairs after the matching."""

    kind: str
    registered: int
    model: Any
    verified: int


def map_sequential_then_exhaustive(db_path: Path, image_dir: Path, names: List[str], camera: WorkCamera,
                                   opts: SfmOptions, work: Path, match: Matcher,
                                   timings: Dict[str, float], deadline: float = math.inf) -> List[Mapping]:
    """Match and map sequentially, then exhaustively when the clip is short enough and the
    sequential model registered fewer than ``fallback_share`` of its frames; the mappings tried,
    in order (the database holds the last one's matches).

    Exhaustive matching keeps the sequential matches and matches only the other pairs. When the
    sequential matches link too few frames (:func:`builders.sfm.database.largest_linked_set`) for
    any model of them to reach ``fallback_share``, the fallback is certain: the exhaustive model
    is mapped first, and the sequential one (from a copy of its matches) only when it could still
    win, i.e. when the exhaustive model registers no more frames than the sequential matches link.
    The choice is then the same as mapping both, at the cost of one mapping fewer."""
    n = len(names)
    short = n <= opts.exhaustive_max_frames
    t0 = time.perf_counter()
    match("sequential")
    timings["matching_sequential_s"] = time.perf_counter() - t0
    seq_verified = verified_pairs(db_path)
    reach = largest_linked_set(db_path)
    sequential: List[Mapping] = []
    sequential_db = None
    if short and reach < opts.fallback_share * n:
        sequential_db = copy_database(db_path, work / "database-sequential.db")
    else:
        sequential = [_mapped("sequential", db_path, image_dir, work, opts, camera, timings, deadline, seq_verified)]
        if not short or sequential[0].registered >= opts.fallback_share * n:
            return sequential
    t0 = time.perf_counter()
    match("exhaustive")
    timings["matching_exhaustive_s"] = time.perf_counter() - t0
    exhaustive = _mapped("exhaustive", db_path, image_dir, work, opts, camera, timings, deadline, verified_pairs(db_path))
    if sequential_db is not None and exhaustive.registered <= reach:
        sequential = [_mapped("sequential", sequential_db, image_dir, work, opts, camera, timings, deadline, seq_verified)]
    return sequential + [exhaustive]


def _mapped(kind: str, db_path: Path, image_dir: Path, work: Path, opts: SfmOptions, camera: WorkCamera,
            timings: Dict[str, float], deadline: float, verified: int) -> Mapping:
    """:func:`map_once` of the database's matches of ``kind`` into ``work/sparse-<kind>``, timed."""
    t1 = time.perf_counter()
    model = map_once(db_path, image_dir, work / f"sparse-{kind}", opts, not camera.given, camera.distortion, deadline)
    timings[f"mapping_{kind}_s"] = time.perf_counter() - t1
    return Mapping(kind, model.num_reg_images() if model is not None else 0, model, verified)


def support(model, camera: WorkCamera, qa: QAOptions) -> tuple:
    """Order of preference between models of one clip: plausible focal (by ``qa``), registered,
    lower error."""
    if model is None:
        return (False, 0, 0.0)
    ok = camera.given or plausible(model_focal(model), camera, qa)
    return (ok, model.num_reg_images(), -float(model.compute_mean_reprojection_error()))


def needs_restart(model, camera: WorkCamera, qa: QAOptions) -> bool:
    """An unknown camera that gave no model or an implausible focal (by ``qa``). A partial model,
    or a focal far from its prior, is no reason by itself: restarts cost a mapping each."""
    if camera.given:
        return False
    return model is None or not plausible(model_focal(model), camera, qa)


def attempt(model, start_focal_px: float, start: str) -> Dict[str, Any]:
    """One mapping start as recorded in the camera's ``attempts``."""
    return {"start_focal_px": start_focal_px, "start": start, "registered": model.num_reg_images() if model else 0,
            "focal_px": model_focal(model) if model else None,
            "mean_reproj_error_px": float(model.compute_mean_reprojection_error()) if model else None}


def restart(db_path: Path, image_dir: Path, out: Path, camera: WorkCamera, opts: SfmOptions, model,
            deadline: float, qa: QAOptions):
    """Map again from each restart prior (stopping once a restart reaches the same plausible focal
    as the best model so far, or at ``deadline``, a ``time.perf_counter()`` value); returns the
    best-supported model (plausible by ``qa``) and the attempts made (a start skipped for time
    says ``"skipped": "budget"``)."""
    best, attempts = model, []
    for fov in RESTART_FOVS_DEG:
        start = focal_from_fov(camera.width, fov)
        if abs(start / camera.focal_prior_px - 1) < 0.05:
            continue
        if time.perf_counter() > deadline:
            attempts.append(dict(attempt(None, start, f"restart-fov-{fov:g}"), skipped="budget"))
            break
        set_focal(db_path, camera, start)
        try:
            candidate = map_once(db_path, image_dir, out / f"fov{fov:g}", opts, True, camera.distortion, deadline)
        except BudgetSpent:
            attempts.append(dict(attempt(None, start, f"restart-fov-{fov:g}"), skipped="budget"))
            break
        attempts.append(attempt(candidate, start, f"restart-fov-{fov:g}"))
        agree = (candidate is not None and best is not None and candidate.num_reg_images() == best.num_reg_images()
                 and abs(model_focal(candidate) / model_focal(best) - 1) < 0.02 and plausible(model_focal(best), camera, qa))
        if support(candidate, camera, qa) > support(best, camera, qa):
            best = candidate
        if agree:  # two starts far apart reach the same plausible focal: the data decide it
            break
    set_focal(db_path, camera, camera.focal_prior_px)
    return best, attempts


def register_leftovers(db_path: Path, image_dir: Path, out: Path, camera: WorkCamera, opts: SfmOptions, model,
                       num_images: int, deadline: float = math.inf):
    """``model`` with the images it left out registered into it where they can be (mapping
    continued from it with relaxed registration thresholds, its camera as refined), or
    ``model`` itself when that registers no more; the frames a split or a weak stretch left out
    are then not dropped without a second try. QA judges the result like any model."""
    if model is None or model.num_reg_images() >= num_images:
        return model
    try:
        grown = map_once(db_path, image_dir, out, opts, not camera.given, camera.distortion, deadline, model, relaxed=True)
    except BudgetSpent:
        return model
    return grown if grown is not None and grown.num_reg_images() > model.num_reg_images() else model


# fewer shared points than this say nothing of how far the object moved between two frames
MIN_SHARED_POINTS = 8
# how many registered frames back the images' motion is measured (QA's still runs are judged
# over stretches of this many frames), and over about how many points per image
MOTION_WINDOW = 30
MOTION_POINTS = 300


def image_motion_px(model, names: Sequence[str], window: int = MOTION_WINDOW) -> Dict[str, List[Optional[float]]]:
    """How far the object moved in the images between registered frames: for each registered
    image of ``names`` (clip order), entry ``d`` is from the registered image ``d + 1`` before it
    (at most ``window``; the first image has none): the median displacement (pixels of the
    model's images, the work frame) of the 3D points both observe, None when they share fewer
    than :data:`MIN_SHARED_POINTS`. About 0 between frames where the object stood still in front
    of the camera (QA's still steps, :func:`builders.qa.still_steps`). Medians are taken over at
    most about :data:`MOTION_POINTS` points per image, the same points in every image."""
    by_name = {image.name: image for image in model.images.values() if image.has_pose}
    order = [name for name in names if name in by_name]
    observed = [by_name[name].get_observation_points2D() for name in order]
    per_image = sum(len(o) for o in observed) / max(len(observed), 1)
    every = max(1, int(math.ceil(per_image / MOTION_POINTS)))  # points with id = 0 mod every: a sample all images share
    tracks = []
    for points in observed:
        ids = np.asarray([int(p.point3D_id) for p in points], dtype=np.int64)
        xy = np.asarray([p.xy for p in points], dtype=np.float64).reshape(-1, 2)
        take = ids % every == 0
        ids, xy = ids[take], xy[take]
        first = np.argsort(ids, kind="stable")
        tracks.append((ids[first], xy[first]))
    return dict(zip(order, _displacements(tracks, window)))


def _displacements(tracks: Sequence[tuple], window: int) -> List[List[Optional[float]]]:
    """For each image's ``(sorted point ids, their xy)``, the median displacement of the points it
    shares with each of the ``window`` images before it, nearest first (None: too few shared)."""
    rows: List[List[Optional[float]]] = []
    for k, (ids, xy) in enumerate(tracks):
        row: List[Optional[float]] = []
        for before_ids, before_xy in reversed(tracks[max(0, k - window):k]):
            at = np.searchsorted(before_ids, ids)
            shared = at < len(before_ids)
            shared[shared] = before_ids[at[shared]] == ids[shared]
            row.append(float(np.median(np.linalg.norm(xy[shared] - before_xy[at[shared]], axis=1)))
                       if shared.sum() >= MIN_SHARED_POINTS else None)
        rows.append(row)
    return rows


def registered_rotations(model) -> Dict[str, List[List[float]]]:
    """Image name → cam_from_world rotation (3×3 nested lists) of every registered image."""
    R = {}
    for image in model.images.values():
        if image.has_pose:
            R[image.name] = np.asarray(image.cam_from_world().rotation.matrix()).tolist()
    return R
