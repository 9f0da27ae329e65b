"""The robust last bundle adjustment (``builders.sfm.refine``): on a reconstruction whose
observations carry localisation noise and a tail of displaced keypoints (as highlights and
outline features give), it recovers the rotations and the focal better than COLMAP's squared
loss, and it is a no-op when switched off."""

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from acciturn_data import so3  # noqa: E402
from builders.sfm.job import SfmOptions  # noqa: E402
from builders.sfm.refine import bundle_options, robust_refit  # noqa: E402

TRUE_FOCAL = 300.0


def _truth():
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig, o.num_points3D = 1, 1, 12, 200
    o.camera_model_id = pycolmap.CameraModelId.SIMPLE_PINHOLE
    o.camera_width = o.camera_height = 224
    o.camera_params = [TRUE_FOCAL, 112.0, 112.0]
    o.num_points2D_without_point3D = 0
    o.sensor_from_rig_translation_stddev = o.sensor_from_rig_rotation_stddev = 0.0
    pycolmap.set_random_seed(0)
    return pycolmap.synthesize_dataset(o)


def _rotations(model) -> np.ndarray:
    return np.asarray([model.images[i].cam_from_world().rotation.matrix() for i in sorted(model.images)])


def _observed(truth, outlier_share: float = 0.08, outlier_px: float = 5.0, noise_px: float = 0.3):
    """``truth`` with Gaussian keypoint noise and a share of observations displaced by
    ``outlier_px`` in a random direction."""
    noisy = pycolmap.Reconstruction(truth)
    rng = np.random.default_rng(0)
    for image in noisy.images.values():
        for p in image.points2D:
            if not p.has_point3D():
                continue
            d = rng.normal(0, noise_px, 2)
            if rng.random() < outlier_share:
                d = rng.normal(0, 1, 2)
                d *= outlier_px / np.linalg.norm(d)
            p.xy = p.xy + d
    return noisy


def test_robust_refit_beats_squared_loss_on_a_heavy_tail():
    truth = _truth()
    noisy = _observed(truth)
    before = _rotations(noisy)
    squared = pycolmap.Reconstruction(noisy)
    pycolmap.bundle_adjustment(squared, bundle_options(SfmOptions(robust_loss_px=0.0), True, False))
    robust = robust_refit(noisy, SfmOptions(), refine_focal=True, distortion=False)
    err_squared = np.median(so3.pairwise_relative_errors_deg(_rotations(squared), _rotations(truth)))
    err_robust = np.median(so3.pairwise_relative_errors_deg(_rotations(robust), _rotations(truth)))
    assert err_robust < 0.5 * err_squared, (err_robust, err_squared)
    (f_squared,), (f_robust,) = ([c.params[0] for c in m.cameras.values()] for m in (squared, robust))
    assert abs(f_robust - TRUE_FOCAL) < 0.5 * abs(f_squared - TRUE_FOCAL), (f_robust, f_squared)
    assert np.array_equal(_rotations(noisy), before)  # a copy is adjusted; the input is left as it was


def test_robust_refit_keeps_a_given_focal_and_can_be_switched_off():
    noisy = _observed(_truth())
    fixed = robust_refit(noisy, SfmOptions(), refine_focal=False, distortion=False)
    (cam,) = fixed.cameras.values()
    assert cam.params[0] == TRUE_FOCAL
    assert robust_refit(noisy, SfmOptions(robust_loss_px=0.0), True, False) is noisy
    assert robust_refit(None, SfmOptions(), True, False) is None
    options = bundle_options(SfmOptions(robust_loss_px=0.7), True, False)
    assert options.ceres.loss_function_type == pycolmap.LossFunctionType.CAUCHY
    assert options.ceres.loss_function_scale == pytest.approx(0.7)
    assert bundle_options(SfmOptions(robust_loss_px=0.0), True, False).ceres.loss_function_type == \
        pycolmap.LossFunctionType.TRIVIAL
