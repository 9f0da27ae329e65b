"""Is the rotation determined by the data? Bundle adjustment re-run around the model's camera.

Unknown camera: bundle adjustment restarted from the focal perturbed by ``±focal_perturbation``,
and bundle adjustment with the focal fixed 1.5x away from it; given camera: the given focal set
free. Every refit uses the loss of the model's own last adjustment
(:func:`builders.sfm.refine.bundle_options`), so that it moves only as far as the data allow.
The changes of the per-frame turn (the median angle between consecutive frames) and of the focal
length are recorded as a :class:`builders.qa.CameraChecks`, which QA judges.

A refit costs in proportion to the model's 2D observations. Past
:data:`builders.sfm.refine.MAX_COMPARED_OBSERVATIONS` a seeded random subset of the points,
adjusted once on its own, stands in for the model in every refit
(:func:`builders.sfm.refine.point_subset`); the counts the statistics are judged by are the
subset's.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from acciturn_data import so3

from ..intrinsics import SourceCamera, focal_from_fov, fov_from_focal
from ..qa import CameraChecks, QAOptions, per_frame_turn_deg
from .job import SfmOptions
from .mapping import at_bound, model_focal, registered_rotations
from .refine import PointSubsets, adjust, bundle_options, fit_error_px, refocused


def _ordered_rotations(model) -> np.ndarray:
    """The registered images' cam_from_world rotations ``(K, 3, 3)``, ordered by image name."""
    R = registered_rotations(model)
    return np.asarray([R[name] for name in sorted(R)], dtype=np.float64)


def _rebundle(model, opts: SfmOptions, start_focal_px: float, distortion: bool):
    """A copy of ``model`` re-adjusted from ``start_focal_px`` with the focal length free."""
    import pycolmap

    m = pycolmap.Reconstruction(model)
    (cam,) = m.cameras.values()
    params = list(cam.params)
    if cam.model == pycolmap.CameraModelId.PINHOLE:  # a given camera: fx and fy are both set free
        aspect = params[1] / params[0]
        params[0], params[1] = start_focal_px / math.sqrt(aspect), start_focal_px * math.sqrt(aspect)
    else:
        params[0] = start_focal_px
    cam.params = params
    pycolmap.bundle_adjustment(m, bundle_options(opts, refine_focal=True, distortion=distortion))
    return m


def _fixed_focal_refit(model, camera: SourceCamera, opts: SfmOptions, sigma: float, turn: float,
                       checks: CameraChecks, qa: QAOptions) -> None:
    """Fill ``checks.fixed_focal_*``: bundle adjustment with the focal fixed at ``f·a`` and
    ``f/a`` (``a = qa.fixed_focal_factor``, default 1.5; targets kept inside the field of view
    ``qa`` calls plausible, and skipped when that leaves them within 20% of ``f``); the refit with
    the lower reprojection error is recorded."""
    f = model_focal(model)
    top = qa.max_fov_with_distortion_deg if camera.distortion else qa.max_fov_deg
    lo, hi = focal_from_fov(camera.width, top) * sigma, focal_from_fov(camera.width, qa.min_fov_deg) * sigma
    err0 = max(fit_error_px(model), 1e-12)
    best = None
    for factor in (qa.fixed_focal_factor, 1 / qa.fixed_focal_factor):
        target = min(max(f * factor, lo), hi)
        if abs(target / f - 1) < 0.2:
            continue
        m = refocused(model, opts, [target], camera.distortion)
        err = fit_error_px(m)
        ratio = err / err0 if math.isfinite(err) else math.inf
        change = abs(per_frame_turn_deg(_ordered_rotations(m)) / turn - 1)
        if best is None or ratio < best[1]:
            best = (target / sigma, ratio, change)
    if best is not None:
        checks.fixed_focal_px, checks.fixed_focal_error_ratio, checks.fixed_focal_turn_change = best


def camera_checks(model, camera: SourceCamera, opts: SfmOptions, sigma: float, qa: QAOptions,
                  subsets: Optional[PointSubsets] = None) -> CameraChecks:
    """The statistics of :class:`builders.qa.CameraChecks` for ``model``, whose camera is in
    work-frame pixels (``sigma`` work pixels per source pixel); ``camera`` is the source camera,
    ``qa`` the build's QA settings that will judge them. The field of view, the bound and the
    turn are the model's; the refits run on :func:`builders.sfm.refine.point_subset` (taken from
    ``subsets``, the clip's, when given)."""
    f = model_focal(model)
    turn = per_frame_turn_deg(_ordered_rotations(model))
    checks = CameraChecks(fov_deg=fov_from_focal(camera.width, f / sigma),
                          focal_at_bound=at_bound(f / sigma, camera), turn_per_frame_deg=turn)
    if model.num_reg_images() < 3 or turn <= 0:
        return checks
    model = (subsets or PointSubsets(opts, not camera.given, camera.distortion))(model)
    f = model_focal(model)
    turn = per_frame_turn_deg(_ordered_rotations(model))
    if camera.given:
        free = _rebundle(model, opts, f, camera.distortion)
        checks.given_focal_free_ratio = model_focal(free) / f
        checks.given_focal_free_turn_change = abs(per_frame_turn_deg(_ordered_rotations(free)) / turn - 1)
        fixed_err = fit_error_px(model)
        checks.given_focal_free_error_gain = 1 - fit_error_px(free) / max(fixed_err, 1e-12)
        return checks
    turn_changes, focal_changes = [], []
    for factor in (1 - opts.focal_perturbation, 1 + opts.focal_perturbation):
        m = _rebundle(model, opts, f * factor, camera.distortion)
        turn_changes.append(abs(per_frame_turn_deg(_ordered_rotations(m)) / turn - 1))
        focal_changes.append(abs(model_focal(m) / f - 1))
    checks.focal_perturb_turn_change = max(turn_changes)
    checks.focal_perturb_focal_change = max(focal_changes)
    checks.num_observations = int(model.compute_num_observations())
    _fixed_focal_refit(model, camera, opts, sigma, turn, checks, qa)
    return checks


def cut_refit_change_deg(model, kept_names, opts: SfmOptions, refine_focal: bool, distortion: bool,
                         subsets: Optional[PointSubsets] = None) -> Optional[float]:
    """How much the rotations of the frames QA keeps depend on the frames it cut at breaks
    (:func:`builders.qa.consistent_frames`): the model (its
    :func:`builders.sfm.refine.point_subset` when large, from ``subsets`` when given)
    adjusted again without the cut frames, under the same loss and with the focal free when it
    was, against the model; the median over pairs of kept frames of the change of their relative
    rotation, degrees. None when nothing was cut or fewer than three frames are kept.

    The cut frames were judged wrong, yet the model's last adjustment fitted the camera and the
    points to them as well; where the images pin the kept frames down, leaving them out moves
    those frames little (0.01-1.33° on 31 of the 40 cut clips of the synthetic-cars builds; the
    other nine moved 1.66° and 2.26-7.55°). A larger
    move means the kept rotations were held where they are partly by wrong frames, and which of
    the two fits is right the images do not say (docs/benchmarks.md, "Frames cut at breaks")."""
    import pycolmap

    kept = set(kept_names)
    registered = {image.name for image in model.images.values() if image.has_pose}
    if len(kept & registered) < 3 or registered <= kept:
        return None
    joint = (subsets or PointSubsets(opts, refine_focal, distortion))(model)
    alone = pycolmap.Reconstruction(joint)
    for image in list(alone.images.values()):
        if image.has_pose and image.name not in kept:
            alone.deregister_frame(image.frame_id)
    adjust(alone, bundle_options(opts, refine_focal, distortion))
    R_joint, R_alone = registered_rotations(joint), registered_rotations(alone)
    names = sorted(n for n in kept if n in R_joint and n in R_alone)
    if len(names) < 3:
        return None
    changes = so3.pairwise_relative_errors_deg(np.asarray([R_alone[n] for n in names]),
                                               np.asarray([R_joint[n] for n in names]))
    return float(np.median(changes))
