"""One clip's SfM in this process: features → matching and mapping → restarts → camera checks.

Use :func:`builders.sfm.isolated.run_sfm_isolated` from a builder.
"""

from __future__ import annotations

import time
from typing import Any, Dict, List

import numpy as np

from ..intrinsics import SourceCamera
from .checks import camera_checks
from .database import camera_model, clear_matches, fresh_database
from .features import extract_features
from .frames import attempts_in_source_frame, work_frame
from .job import SfmJob, SfmOptions, SfmResult
from .mapping import attempt, map_sequential_then_exhaustive, model_focal, needs_restart, registered_rotations, restart


def run_sfm(job: SfmJob) -> SfmResult:
    """Run SfM on ``job`` in this process.

    Geometry runs in the work frame (:mod:`builders.sfm.frames`); focal lengths and K are
    reported in source-frame pixels.

    Matching is sequential (each frame with the next ``overlap``) first; when the largest model
    then registers fewer than ``fallback_share`` of a clip of at most ``exhaustive_max_frames``
    frames, the clip is matched exhaustively and mapped again, and the model registering more
    frames wins (the sequential one on ties: it has fewer wrong matches across symmetric sides).
    An unknown focal that needs it is then mapped again from other priors
    (:func:`builders.sfm.mapping.restart`).
    """
    from PIL import Image  # noqa: F401  (Pillow before pycolmap)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    opts, names, work = job.opts, job.names, job.work
    frame = work_frame(job.camera, job.to_source)
    db_path = fresh_database(work)
    timings: Dict[str, float] = {}
    t0 = time.perf_counter()
    match = extract_features(db_path, job.image_dir, names, frame.camera, opts, job.mask_dir, frame.to_work, work)
    timings["features_s"] = time.perf_counter() - t0
    tried = map_sequential_then_exhaustive(db_path, job.image_dir, names, frame.camera, opts, work, match, timings)
    chosen = max(tried, key=lambda m: (m.registered, m.kind == "sequential"))
    best = chosen.model
    attempts = [attempt(best, frame.camera.focal_prior_px, frame.camera.focal_source)]
    if needs_restart(best, frame.camera, opts, len(names)):
        t1 = time.perf_counter()
        if chosen.kind != tried[-1].kind:  # the database holds the other matching: redo the winner's
            clear_matches(db_path)
            match(chosen.kind)
        best, more = restart(db_path, job.image_dir, work / f"sparse-{chosen.kind}-restarts", frame.camera, opts, best)
        attempts += more
        timings["mapping_restarts_s"] = time.perf_counter() - t1
    label = f"sequential-{opts.overlap}" if chosen.kind == "sequential" else "exhaustive (sequential registered too few)"
    cam_record = _camera_record(job.camera, frame.sigma, attempts_in_source_frame(attempts, frame.sigma))
    if best is None:
        return SfmResult(False, "no SfM model (too few matches)", num_images=len(names), matching=label,
                         verified_pairs=chosen.verified, timings_s=timings, camera=cam_record)
    t2 = time.perf_counter()
    cam_record.update(_refined_camera(best, job.camera, opts, frame.sigma))
    timings["camera_checks_s"] = time.perf_counter() - t2
    R = registered_rotations(best)
    return SfmResult(True, None, registered=len(R), num_images=len(names), num_points3d=best.num_points3D(),
                     mean_reproj_error_px=float(best.compute_mean_reprojection_error()), matching=label,
                     verified_pairs=chosen.verified, R=R, timings_s=timings, camera=cam_record)


def _camera_record(source: SourceCamera, sigma: float, attempts: List[Dict[str, Any]]) -> Dict[str, Any]:
    """What :attr:`SfmResult.camera` records before a model exists (source-frame pixels)."""
    return {"given": source.given, "focal_prior_px": source.focal_prior_px, "focal_source": source.focal_source,
            "width": source.width, "height": source.height, "model": camera_model(source)[0], "work_scale": sigma,
            "attempts": attempts}


def _refined_camera(model, source: SourceCamera, opts: SfmOptions, sigma: float) -> Dict[str, Any]:
    """The model's camera in source-frame pixels (``focal_refined_px``, ``K``, ``extra_params``)
    and its camera checks."""
    (cam,) = model.cameras.values()
    K_source = np.diag([1 / sigma, 1 / sigma, 1.0]) @ np.asarray(cam.calibration_matrix())
    return {"focal_refined_px": model_focal(model) / sigma, "K": K_source.tolist(),
            "extra_params": [float(cam.params[i]) for i in cam.extra_params_idxs()],
            "checks": camera_checks(model, source, opts, sigma).to_dict()}
