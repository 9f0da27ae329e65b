"""One clip's SfM in this process: features → matching and mapping → robust last adjustment and
the depth-reversed twin → camera checks → restarts (when doubtful) → leftovers registered → for a
given camera whose model QA rejects, a mapping with the focal freed → for a model QA cuts at
breaks, the kept frames adjusted without the cut ones.

Use :func:`builders.sfm.isolated.run_sfm_isolated` from a builder.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np

from ..intrinsics import SourceCamera
from ..qa import CameraChecks, CameraFit, QAOptions, camera_problem, judge, motion_matrix
from .checks import camera_checks, cut_refit_change_deg
from .database import camera_model, clear_matches, fresh_database
from .features import extract_features
from .frames import attempts_in_source_frame, work_frame
from .job import SfmJob, SfmOptions, SfmResult
from .mapping import (BudgetSpent, attempt, image_motion_px, map_once, map_sequential_then_exhaustive, model_focal,
                      needs_restart, register_leftovers, registered_rotations, restart)
from .refine import PointSubsets, better_of_twins, refocused, robust_refit


# no restart begins after this share of the clip's time budget: the model in hand and its camera
# checks must still fit in it
RESTART_SHARE_OF_BUDGET = 0.6
# seconds of the budget kept for the camera checks after the last mapping
CHECKS_RESERVE_S = 15.0


@dataclass
class _Run:
    """One :func:`run_sfm` call: its job, the work frame's scale ``sigma`` (work pixels per
    source pixel), the point subsets its models share (:class:`builders.sfm.refine.PointSubsets`),
    and what it records as it goes: stage seconds and the twin comparisons."""

    job: SfmJob
    sigma: float
    subsets: PointSubsets
    timings: Dict[str, float] = field(default_factory=dict)
    twins: List[Dict[str, Any]] = field(default_factory=list)


def run_sfm(job: SfmJob) -> SfmResult:
    """Run SfM on ``job`` in this process.

    Geometry runs in the work frame (:mod:`builders.sfm.frames`); focal lengths and K are
    reported in source-frame pixels.

    Matching is sequential (each frame with the next ``overlap``) first; when the largest model
    then registers fewer than ``fallback_share`` of a clip of at most ``exhaustive_max_frames``
    frames (or cannot: its matches link too few frames), the clip is matched exhaustively and
    mapped again, and the model registering more frames wins (the sequential one on ties: it has
    fewer wrong matches across symmetric sides); see
    :func:`builders.sfm.mapping.map_sequential_then_exhaustive`.
    The chosen model is bundle-adjusted once more under a robust loss and replaced by its
    depth-reversed twin when that fits better (:mod:`builders.sfm.refine`). An unknown camera is then checked (:mod:`builders.sfm.checks`),
    and mapped again from other priors (:func:`builders.sfm.mapping.restart`) only when it is
    doubtful: no model, an implausible focal, or checks that QA would reject. A given camera whose
    model QA rejects is mapped once more with its focal free, then brought back to it
    (:func:`_given_focal_freed`). When QA cuts the final model at breaks, the kept frames'
    dependence on the cut ones is measured (:func:`_with_cut_refit`).
    """
    from PIL import Image  # noqa: F401  (Pillow before pycolmap)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    opts, names, work = job.opts, job.names, job.work
    frame = work_frame(job.camera, job.to_source)
    db_path = fresh_database(work)
    run = _Run(job, frame.sigma, PointSubsets(opts, not job.camera.given, job.camera.distortion))
    timings = run.timings
    t0 = time.perf_counter()
    restart_deadline = t0 + RESTART_SHARE_OF_BUDGET * opts.time_budget_s
    match = extract_features(db_path, job.image_dir, names, frame.camera, opts, job.mask_dir, frame.to_work, work)
    timings["features_s"] = time.perf_counter() - t0
    deadline = t0 + opts.time_budget_s - CHECKS_RESERVE_S
    try:
        tried = map_sequential_then_exhaustive(db_path, job.image_dir, names, frame.camera, opts, work, match, timings,
                                               deadline)
    except BudgetSpent as exc:
        return SfmResult(False, f"gave up: budget ({exc}; sfm.time_budget_s allows more)", num_images=len(names),
                         timings_s=timings, camera=_camera_record(job.camera, frame.sigma, []))
    chosen = max(tried, key=lambda m: (m.registered, m.kind == "sequential"))
    mapped = chosen.model
    attempts = [attempt(mapped, frame.camera.focal_prior_px, frame.camera.focal_source)]
    best = _robust(mapped, run)
    refined = _checked(best, run)
    if needs_restart(best, frame.camera, job.qa) or _doubtful(refined, job.camera, job.qa):
        t1 = time.perf_counter()
        if chosen.kind != tried[-1].kind:  # the database holds the other matching: redo the winner's
            clear_matches(db_path)
            match(chosen.kind)
        # restarts compete with the model as mapped, before its robust refit, like with like
        winner, more = restart(db_path, job.image_dir, work / f"sparse-{chosen.kind}-restarts", frame.camera, opts,
                               mapped, restart_deadline, job.qa)
        attempts += more
        timings["mapping_restarts_s"] = time.perf_counter() - t1
        if winner is not mapped:
            best = _robust(winner, run)
            refined = _checked(best, run)
    if best is not None and best.num_reg_images() < len(names):
        t3 = time.perf_counter()
        grown = register_leftovers(db_path, job.image_dir, work / "sparse-leftovers", frame.camera, opts, best, len(names),
                                   deadline)
        timings["mapping_leftovers_s"] = time.perf_counter() - t3
        if grown is not best:
            attempts.append(dict(attempt(grown, model_focal(best), "leftovers"), registered_before=best.num_reg_images()))
            best = _robust(grown, run)
            refined = _checked(best, run)
    if job.camera.given and best is not None and _rejected(best, refined, job):
        t4 = time.perf_counter()
        best, refined = _given_focal_freed(db_path, run, frame.camera, best, refined, attempts, deadline)
        timings["mapping_given_focal_freed_s"] = time.perf_counter() - t4
    label = f"sequential-{opts.overlap}"
    if chosen.kind == "exhaustive":
        mapped_sequential = any(m.kind == "sequential" for m in tried)
        label = f"exhaustive (sequential {'registered' if mapped_sequential else 'matches link'} too few)"
    cam_record = _camera_record(job.camera, frame.sigma, attempts_in_source_frame(attempts, frame.sigma))
    if best is None:
        return SfmResult(False, "no SfM model (too few matches)", num_images=len(names), matching=label,
                         verified_pairs=chosen.verified, timings_s=timings, camera=cam_record)
    motion = image_motion_px(best, job.names)
    refined = _with_cut_refit(best, refined, run, motion)
    cam_record.update(refined, depth_reversal=run.twins)
    R = registered_rotations(best)
    return SfmResult(True, None, registered=len(R), num_images=len(names), num_points3d=best.num_points3D(),
                     mean_reproj_error_px=float(best.compute_mean_reprojection_error()), matching=label,
                     verified_pairs=chosen.verified, R=R, timings_s=timings, camera=cam_record,
                     motion_px=motion)


def _judged(model, refined: Dict[str, Any], job: SfmJob, motion: Optional[Dict[str, Any]] = None):
    """``(names, judgement)``: the registered frames' names in clip order and QA's
    :func:`builders.qa.judge` of ``model`` as the clip would ship it (the build's QA settings,
    frames numbered by ``job.positions``, the images' motion ``motion`` of
    :func:`builders.sfm.mapping.image_motion_px`, measured here when not given);
    ``(names, None)`` with no frame registered."""
    R = registered_rotations(model)
    positions = job.positions if job.positions is not None else range(len(job.names))
    order = [(p, name) for p, name in zip(positions, job.names) if name in R]
    names = [name for _, name in order]
    if not order:
        return names, None
    if motion is None:
        motion = image_motion_px(model, names)
    return names, judge(np.asarray([R[name] for name in names]), np.asarray([p for p, _ in order]), len(job.names),
                        float(model.compute_mean_reprojection_error()), job.qa, _camera_fit(refined, job.camera),
                        motion_matrix([motion.get(name) for name in names]))


def _rejected(model, refined: Dict[str, Any], job: SfmJob) -> Optional[str]:
    """QA's reason for rejecting ``model`` as the clip would ship it (:func:`_judged`), or None
    when it passes."""
    _, judgement = _judged(model, refined, job)
    return "no registered frames" if judgement is None else judgement.reason


def _with_cut_refit(model, refined: Dict[str, Any], run: _Run, motion: Dict[str, Any]) -> Dict[str, Any]:
    """``refined`` with ``checks.cut_refit_change_deg`` set when QA (with the images' motion
    ``motion`` of ``model``) cuts ``model`` at breaks (:func:`builders.sfm.checks.cut_refit_change_deg`,
    the time added to ``run.timings["camera_checks_s"]``); ``refined`` itself otherwise."""
    if not refined:
        return refined
    job = run.job
    names, judgement = _judged(model, refined, job, motion)
    if judgement is None or judgement.keep.all():
        return refined
    t = time.perf_counter()
    kept = [name for name, k in zip(names, judgement.keep) if k]
    change = cut_refit_change_deg(model, kept, job.opts, not job.camera.given, job.camera.distortion, run.subsets)
    run.timings["camera_checks_s"] = run.timings.get("camera_checks_s", 0.0) + time.perf_counter() - t
    if change is None:
        return refined
    return dict(refined, checks=dict(refined["checks"], cut_refit_change_deg=change))


def _given_focal_freed(db_path, run: _Run, cam, model, refined: Dict[str, Any], attempts: List[Dict[str, Any]],
                       deadline: float):
    """A given camera whose model QA rejects: map again with the focal free from the given value,
    then bring the focal back to the given one (:func:`builders.sfm.refine.refocused`, then a
    robust adjustment with it fixed). On nearly orthographic views a mapping held at the true
    focal can settle into a wrong model (depth-reversed, folded) that a free focal escapes; the
    rotations shipped are still those of the given camera. Returns the model and its camera record
    that ship: the new one when QA passes it, else ``model`` and ``refined``. ``cam``: the given
    camera in the work frame."""
    job = run.job
    opts = job.opts
    try:
        freed = map_once(db_path, job.image_dir, job.work / "sparse-given-focal-freed", opts, True, cam.distortion, deadline)
    except BudgetSpent:
        attempts.append(dict(attempt(None, cam.fx, "given-focal-freed"), skipped="budget"))
        return model, refined
    attempts.append(attempt(freed, cam.fx, "given-focal-freed"))
    if freed is None:
        return model, refined
    back = _robust(refocused(robust_refit(freed, opts, True, cam.distortion), opts, [cam.fx, cam.fy], cam.distortion),
                   run)
    checked = _checked(back, run)
    if _rejected(back, checked, job):
        return model, refined
    attempts[-1]["shipped"] = True
    return back, checked


def _robust(model, run: _Run):
    """:func:`builders.sfm.refine.robust_refit` of ``model`` under the job's camera (focal free
    when unknown) and options, then the better fitting of it and its depth-reversed twin
    (:func:`builders.sfm.refine.better_of_twins`, recorded in ``run.twins``); the time is added
    to ``run.timings["robust_adjustment_s"]``."""
    if model is None:
        return None
    job = run.job
    t = time.perf_counter()
    refit = robust_refit(model, job.opts, not job.camera.given, job.camera.distortion)
    chosen, ratio = better_of_twins(refit, job.opts, not job.camera.given, job.camera.distortion, run.subsets)
    if ratio is not None:
        run.twins.append({"twin_error_ratio": ratio, "twin_shipped": chosen is not refit})
    run.timings["robust_adjustment_s"] = run.timings.get("robust_adjustment_s", 0.0) + time.perf_counter() - t
    return chosen


def _checked(model, run: _Run) -> Dict[str, Any]:
    """:func:`_refined_camera` of ``model`` (empty without a model) under the job's camera, SfM
    options and QA settings, its time added to ``run.timings["camera_checks_s"]``."""
    if model is None:
        return {}
    t = time.perf_counter()
    job = run.job
    refined = _refined_camera(model, job.camera, job.opts, run.sigma, job.qa, run.subsets)
    run.timings["camera_checks_s"] = run.timings.get("camera_checks_s", 0.0) + time.perf_counter() - t
    return refined


def _doubtful(refined: Dict[str, Any], source: SourceCamera, qa: QAOptions) -> bool:
    """An unknown camera whose checks fail QA's camera judgement (:func:`builders.qa.camera_problem`)
    under the build's QA settings ``qa``."""
    if not refined or source.given:
        return False
    return camera_problem(_camera_fit(refined, source), qa) is not None


def _camera_fit(refined: Dict[str, Any], source: SourceCamera) -> CameraFit:
    """The :class:`builders.qa.CameraFit` QA judges: ``refined`` (:func:`_checked`'s record of a
    model's camera) of the clip's ``source`` camera."""
    return CameraFit(source.given, refined["focal_refined_px"], CameraChecks.from_dict(refined["checks"]), source.distortion)


def _camera_record(source: SourceCamera, sigma: float, attempts: List[Dict[str, Any]]) -> Dict[str, Any]:
    """What :attr:`SfmResult.camera` records before a model exists (source-frame pixels)."""
    return {"given": source.given, "focal_prior_px": source.focal_prior_px, "focal_source": source.focal_source,
            "width": source.width, "height": source.height, "model": camera_model(source)[0], "work_scale": sigma,
            "attempts": attempts}


def _refined_camera(model, source: SourceCamera, opts: SfmOptions, sigma: float, qa: QAOptions,
                    subsets: PointSubsets) -> Dict[str, Any]:
    """The model's camera in source-frame pixels (``focal_refined_px``, ``K``, ``extra_params``)
    and its camera checks (fixed-focal refits placed by ``qa``, on the point subset from
    ``subsets``)."""
    (cam,) = model.cameras.values()
    K_source = np.diag([1 / sigma, 1 / sigma, 1.0]) @ np.asarray(cam.calibration_matrix())
    return {"focal_refined_px": model_focal(model) / sigma, "K": K_source.tolist(),
            "extra_params": [float(cam.params[i]) for i in cam.extra_params_idxs()],
            "checks": camera_checks(model, source, opts, sigma, qa, subsets).to_dict()}
