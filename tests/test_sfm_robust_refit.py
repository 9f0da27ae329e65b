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
from helpers import synthetic_reconstruction  # noqa: E402

TRUE_FOCAL = 300.0


def _truth():
    return synthetic_reconstruction(200, TRUE_FOCAL)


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


def test_refocused_moves_a_given_cameras_focals_and_keeps_the_rotations():
    """``refocused`` sets fx and fy of a PINHOLE camera to the targets (the focal fixed there) and
    the cameras follow: starting 30% off the truth, the rotations end within noise of it."""
    from builders.sfm.refine import refocused

    truth = _truth()
    pinhole = pycolmap.Reconstruction(_observed(truth, outlier_share=0.0))
    (cam,) = pinhole.cameras.values()
    cam.model = pycolmap.CameraModelId.PINHOLE
    cam.params = [TRUE_FOCAL * 0.7, TRUE_FOCAL * 0.7, 112.0, 112.0]
    pycolmap.bundle_adjustment(pinhole, bundle_options(SfmOptions(), refine_focal=False, distortion=False))
    off = np.median(so3.pairwise_relative_errors_deg(_rotations(pinhole), _rotations(truth)))
    back = refocused(pinhole, SfmOptions(), [TRUE_FOCAL, TRUE_FOCAL * 1.001], distortion=False)
    (moved,) = back.cameras.values()
    assert list(moved.params[:2]) == pytest.approx([TRUE_FOCAL, TRUE_FOCAL * 1.001], rel=1e-12)
    assert list(cam.params[:2]) == [TRUE_FOCAL * 0.7, TRUE_FOCAL * 0.7]  # the input is left as it was
    err = np.median(so3.pairwise_relative_errors_deg(_rotations(back), _rotations(truth)))
    assert err < 0.2 * off, (err, off)


def _turntable_truth(focal: float = 1400.0, steps_deg: float = 5.0, num_points: int = 200):
    """A small object turning before a distant camera (a 9° field of view at the default focal):
    12 views 5° apart about the vertical axis, the object's points within 0.5 of its centre at a
    distance of 10. Nearly orthographic views: a model and its depth-reversed twin project almost
    alike. Built by moving the points and cameras of a synthetic dataset and projecting again."""
    from scipy.spatial.transform import Rotation

    model = synthetic_reconstruction(num_points, focal, pinhole=True)
    for point_id in list(model.point3D_ids()):  # a point the dataset let one view see alone
        if model.point3D(point_id).track.length() < 2:
            model.delete_point3D(point_id)
    rng = np.random.default_rng(2)
    for point_id in model.point3D_ids():
        d = rng.normal(size=3)
        model.point3D(point_id).xyz = 0.5 * d / np.linalg.norm(d) * rng.random() ** (1 / 3)
    tilt = Rotation.from_euler("x", 20.0, degrees=True).as_matrix()
    (cam,) = model.cameras.values()
    for k, image_id in enumerate(sorted(model.images)):
        image = model.images[image_id]
        R = tilt @ Rotation.from_euler("y", steps_deg * k, degrees=True).as_matrix()
        model.frame(image.frame_id).rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), np.array([0.0, 0.0, 10.0]))
    for image in model.images.values():
        pose = image.cam_from_world()
        R, t = np.asarray(pose.rotation.matrix()), np.asarray(pose.translation)
        for p in image.points2D:
            if p.has_point3D():
                X = R @ np.asarray(model.point3D(p.point3D_id).xyz) + t
                p.xy = np.asarray(cam.img_from_cam(X)).ravel()
    return model


def test_the_depth_reversed_twin_turns_the_other_way_and_loses_to_the_right_model():
    from builders.sfm.refine import better_of_twins, depth_reversed

    truth = _observed(_truth(), outlier_share=0.0)
    twin = depth_reversed(truth)
    R, T = _rotations(truth), _rotations(twin)
    S = np.diag([1.0, 1.0, -1.0])
    for i in range(1, len(R)):
        rel, rel_twin = R[i] @ R[0].T, T[i] @ T[0].T
        assert np.allclose(rel_twin, S @ rel @ S, atol=1e-9)  # the same angle about an axis mirrored in depth
    assert np.median(so3.pairwise_relative_errors_deg(T, R)) > 20.0
    kept, ratio = better_of_twins(truth, SfmOptions(), refine_focal=False, distortion=False)
    assert kept is truth and ratio > 1.5, ratio


@pytest.mark.parametrize("num_points", [200, 16000])  # 16000: past MAX_COMPARED_OBSERVATIONS, compared on a subset
def test_a_depth_reversed_model_is_replaced_by_its_twin(num_points):
    from builders.sfm.refine import MAX_COMPARED_OBSERVATIONS, better_of_twins, depth_reversed

    truth = _turntable_truth(num_points=num_points)
    assert (truth.compute_num_observations() > MAX_COMPARED_OBSERVATIONS) == (num_points > 10000)
    noisy = _observed(truth, outlier_share=0.0, noise_px=0.2)
    reversed_model = depth_reversed(noisy)
    pycolmap.bundle_adjustment(reversed_model, bundle_options(SfmOptions(), refine_focal=False, distortion=False))
    wrong = np.median(so3.pairwise_relative_errors_deg(_rotations(reversed_model), _rotations(truth)))
    chosen, ratio = better_of_twins(reversed_model, SfmOptions(), refine_focal=False, distortion=False)
    right = np.median(so3.pairwise_relative_errors_deg(_rotations(chosen), _rotations(truth)))
    assert chosen is not reversed_model and ratio < 1.0, ratio
    assert wrong > 5.0 and right < 0.2 * wrong, (wrong, right)
