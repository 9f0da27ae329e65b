"""The model's last bundle adjustment, with a robust loss; and the bundle-adjustment settings
every later refit of the clip (the camera checks) shares with it.

COLMAP's incremental mapper ends on bundle adjustment of *squared* reprojection errors. A few
observations do not follow a point of the surface (a keypoint on a highlight that slides as the
object turns, on a shading edge, on what is left of the outline): their residuals are the heavy
tail (on the synthetic cars the 90th percentile is 3x the median) and under a squared loss they
pull the cameras. Re-adjusted with a Cauchy loss of scale ``SfmOptions.robust_loss_px`` (pixels of
the work frame, :mod:`builders.sfm.frames`, the pixels features were detected in), the tail counts
for little and the rotations and the focal follow the observations that agree. Measured in
docs/benchmarks.md ("A robust last bundle adjustment").

The principal point stays fixed (as in mapping); the focal is free only for an unknown camera.

The adjusted model is then compared with its depth-reversed twin (:func:`better_of_twins`):
on nearly orthographic views both explain the images almost alike and the mapper can settle into
either; the one that fits better ships.
"""

from __future__ import annotations

import math
from typing import Any, List, Optional, Tuple

import numpy as np

from .job import SfmOptions


def bundle_options(opts: SfmOptions, refine_focal: bool, distortion: bool):
    """pycolmap bundle-adjustment options of the clip: principal point fixed, the focal free or
    not, the radial term free when the camera has one, the loss of ``opts.robust_loss_px``
    (squared when 0), stopping when an iteration lowers the cost by under 1e-6 of it, no summary
    printed."""
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = refine_focal
    ba.refine_principal_point = False
    ba.refine_extra_params = distortion
    ba.print_summary = False
    ba.ceres.solver_options.num_threads = max(opts.num_threads, 1)
    # Ceres' own convergence test (COLMAP sets 0 and runs up to 100 iterations): under the robust
    # loss the last iterations move the focal by under 0.5% and cost 2.5-4x the time
    ba.ceres.solver_options.function_tolerance = 1e-6
    if opts.robust_loss_px > 0:
        ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        ba.ceres.loss_function_scale = float(opts.robust_loss_px)
    return ba


def filter_max_reproj_error_px() -> float:
    """The incremental mapper's point filter threshold (COLMAP's default, 4 px)."""
    import pycolmap

    return float(pycolmap.IncrementalPipelineOptions().mapper.filter_max_reproj_error)


def fit_error_px(model) -> float:
    """The model's mean reprojection error as COLMAP reports it (the mean over its points of each
    point's mean error, pixels of its camera), each point's error capped at the incremental
    mapper's filter threshold: a refit that carries a few weakly seen points off (behind a camera,
    where their error is unbounded) is judged by the points that stay, the carried ones counting
    as outliers. Nothing is removed, so a model and its refits are compared over the same points."""
    cap = filter_max_reproj_error_px()
    errors = np.asarray([p.error for p in model.points3D.values()], dtype=np.float64)
    if not errors.size:
        return math.inf
    errors[~np.isfinite(errors)] = cap
    return float(np.minimum(errors, cap).mean())


def adjust(model, ba) -> None:
    """Bundle-adjust ``model`` in place under the options ``ba``, then drop the points the
    incremental mapper would drop (reprojection error or triangulation angle past its filter, or
    behind a camera); if any were dropped, adjust and filter once more.

    Under a robust loss a point seen a few times with a large residual weighs almost nothing, and
    a step can carry it behind a camera, where its reprojection error is unbounded; the mapper's
    own filter, run after each of its global adjustments, removes such points here too."""
    import pycolmap

    max_error = filter_max_reproj_error_px()
    min_tri_angle = pycolmap.IncrementalPipelineOptions().mapper.filter_min_tri_angle
    for _ in range(2):
        pycolmap.bundle_adjustment(model, ba)
        if not pycolmap.ObservationManager(model).filter_all_points3D(max_error, min_tri_angle):
            break


def robust_refit(model, opts: SfmOptions, refine_focal: bool, distortion: bool):
    """A copy of ``model`` adjusted (:func:`adjust`) under :func:`bundle_options` (``model``
    itself when ``opts.robust_loss_px`` is 0 or ``model`` is None)."""
    import pycolmap

    if model is None or opts.robust_loss_px <= 0:
        return model
    refit = pycolmap.Reconstruction(model)
    adjust(refit, bundle_options(opts, refine_focal, distortion))
    return refit


# Observations the camera checks' refits and the twin comparison run on at most. On templeRing (47 views of 640 px, 49.5k observations)
# a 15k subset gives the fixed-focal error ratios x1.478 / x1.751 for x1.476 / x1.769 and the
# same perturbation outcome at a third of the time; a decisive refit of 15k observations needs
# its error within x1.0002 of the model's to reach QA's ambiguity limit (χ² 6.63).
MAX_COMPARED_OBSERVATIONS = 15_000


def point_subset(model, opts: SfmOptions, refine_focal: bool, distortion: bool):
    """``model`` itself when it has at most :data:`MAX_COMPARED_OBSERVATIONS` observations; else a
    copy keeping each point with probability ``MAX / observations`` (seeded by ``opts.seed``),
    bundle-adjusted once under :func:`bundle_options` (the focal free if ``refine_focal``), so that
    the refits start from the subset's own optimum."""
    import pycolmap

    n = int(model.compute_num_observations())
    if n <= MAX_COMPARED_OBSERVATIONS:
        return model
    subset = pycolmap.Reconstruction(model)
    ids = sorted(subset.point3D_ids())
    keep = np.random.default_rng(opts.seed).random(len(ids)) < MAX_COMPARED_OBSERVATIONS / n
    for point_id, kept in zip(ids, keep):
        if not kept:
            subset.delete_point3D(point_id)
    pycolmap.bundle_adjustment(subset, bundle_options(opts, refine_focal=refine_focal, distortion=distortion))
    return subset


class PointSubsets:
    """:func:`point_subset` of each model of one clip, built once per model: the twin comparison,
    the camera checks and the cut refit of the same model share it. Models are told apart by
    identity and must not be changed after their subset is built; the cache holds them."""

    def __init__(self, opts: SfmOptions, refine_focal: bool, distortion: bool) -> None:
        self._settings = (opts, refine_focal, distortion)
        self._built: List[Tuple[Any, Any]] = []

    def __call__(self, model):
        """``point_subset(model, ...)`` under the clip's settings, built on the first call."""
        for seen, subset in self._built:
            if seen is model:
                return subset
        subset = point_subset(model, *self._settings)
        self._built.append((model, subset))
        return subset


def refocused(model, opts: SfmOptions, focal_params, distortion: bool, steps: int = 2):
    """A copy of ``model`` whose camera's focal parameters (``f``, or ``fx, fy``; work-frame
    pixels) are moved to ``focal_params`` in ``steps`` geometric steps, each followed by bundle
    adjustment under :func:`bundle_options` with the focal *fixed*, so that the points follow the
    camera instead of landing behind it."""
    import pycolmap

    m = pycolmap.Reconstruction(model)
    (cam,) = m.cameras.values()
    idxs = list(cam.focal_length_idxs())
    start = [float(cam.params[i]) for i in idxs]
    ba = bundle_options(opts, refine_focal=False, distortion=distortion)
    for k in range(1, steps + 1):
        params = list(cam.params)
        for i, s, t in zip(idxs, start, focal_params):
            params[i] = s * (t / s) ** (k / steps)
        cam.params = params
        pycolmap.bundle_adjustment(m, ba)
    return m


def depth_reversed(model):
    """The model's depth-reversed (Necker) twin, a copy: the world reflected in depth about the
    points' median ``c`` (``X → S (X - c)``, ``S = diag(1, 1, -1)``) and every camera turned to
    match (``R → S R S``, ``t → t + R c``, cam_from_world). In each camera the twin's points lie
    where the model's do, mirrored in depth about the object's centre: under orthographic
    projection both project every point alike, the twin turning the other way about an axis
    mirrored in depth. Only perspective tells them apart, weakly on the nearly orthographic views
    of a small object, so the mapper can settle into either."""
    import pycolmap

    twin = pycolmap.Reconstruction(model)
    S = np.diag([1.0, 1.0, -1.0])
    c = np.median(np.asarray([p.xyz for p in twin.points3D.values()]), axis=0)
    for point_id in twin.point3D_ids():
        point = twin.point3D(point_id)
        point.xyz = S @ (np.asarray(point.xyz) - c)
    for image in twin.images.values():
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        R = np.asarray(pose.rotation.matrix())
        twin.frame(image.frame_id).rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(S @ R @ S), np.asarray(pose.translation) + R @ c)
    return twin


def better_of_twins(model, opts: SfmOptions, refine_focal: bool, distortion: bool,
                    subsets: Optional[PointSubsets] = None):
    """``(model or its twin, twin_error_ratio)``: the :func:`depth_reversed` twin of ``model``
    bundle-adjusted under :func:`bundle_options` (no point dropped), its mean reprojection error
    over the model's (each point's capped, :func:`fit_error_px`), compared on
    :func:`point_subset` for a large model; when the twin fits better it replaces the model,
    adjusted whole as :func:`adjust` does (``subsets``: the clip's, when its subsets are shared).
    ``model`` is not changed. On the synthetic-cars
    builds the right models' twins fit x1.04-2.03 worse, and the twin of a depth-reversed model
    80° off fits 1% better and ships 4.9° off (docs/benchmarks.md)."""
    import pycolmap

    if model is None or model.num_reg_images() < 3 or model.num_points3D() < 3:
        return model, None
    ba = bundle_options(opts, refine_focal, distortion)
    probe = (subsets or PointSubsets(opts, refine_focal, distortion))(model)  # the model itself unless large
    twin = depth_reversed(probe)
    pycolmap.bundle_adjustment(twin, ba)
    ratio = fit_error_px(twin) / max(fit_error_px(probe), 1e-12)
    if not ratio < 1.0:
        return model, ratio
    if probe is not model:
        twin = depth_reversed(model)
        pycolmap.bundle_adjustment(twin, ba)
    adjust(twin, ba)
    return twin, ratio
