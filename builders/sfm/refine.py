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
"""

from __future__ import annotations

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
