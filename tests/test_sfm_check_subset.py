"""The camera checks' refits on a large model run on a seeded subset of its points
(``builders.sfm.refine.point_subset``): fewer observations, the same statistics within noise, the
model itself left as it was, and small models checked whole."""

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from builders.intrinsics import source_camera  # noqa: E402
from builders.qa import QAOptions  # noqa: E402
from builders.sfm import checks, refine  # noqa: E402
from builders.sfm.job import SfmOptions  # noqa: E402
from helpers import synthetic_reconstruction  # noqa: E402

FOCAL = 300.0


def _noisy_model(num_points: int):
    """A 12-view synthetic reconstruction, keypoints moved by 0.3 px noise, the focal started 5%
    off so that the checks' refits have something to find."""
    model = synthetic_reconstruction(num_points, FOCAL)
    rng = np.random.default_rng(1)
    for image in model.images.values():
        for p in image.points2D:
            if p.has_point3D():
                p.xy = p.xy + rng.normal(0, 0.3, 2)
    pycolmap.bundle_adjustment(model, checks.bundle_options(SfmOptions(), refine_focal=True, distortion=False))
    return model


def _camera():
    return source_camera(224, 224, fov_deg=40.0)


def test_a_large_model_is_checked_on_a_subset_with_the_same_statistics(monkeypatch):
    model = _noisy_model(2600)
    n = int(model.compute_num_observations())
    assert n > 2 * refine.MAX_COMPARED_OBSERVATIONS
    before = model.summary()
    opts = SfmOptions(num_threads=2)
    subset = refine.point_subset(model, opts, refine_focal=True, distortion=False)
    m = int(subset.compute_num_observations())
    assert 0.8 * refine.MAX_COMPARED_OBSERVATIONS < m < 1.2 * refine.MAX_COMPARED_OBSERVATIONS
    again = refine.point_subset(model, opts, refine_focal=True, distortion=False)
    assert sorted(again.point3D_ids()) == sorted(subset.point3D_ids())  # seeded: the same subset every run

    sub = checks.camera_checks(model, _camera(), opts, 1.0, QAOptions())
    assert model.summary() == before and int(model.compute_num_observations()) == n
    monkeypatch.setattr(refine, "MAX_COMPARED_OBSERVATIONS", 10 ** 9)
    whole = checks.camera_checks(model, _camera(), opts, 1.0, QAOptions())
    assert whole.num_observations == n and sub.num_observations == m
    assert sub.turn_per_frame_deg == whole.turn_per_frame_deg and sub.fov_deg == whole.fov_deg
    assert sub.fixed_focal_px == pytest.approx(whole.fixed_focal_px, rel=0.01)
    assert sub.fixed_focal_error_ratio == pytest.approx(whole.fixed_focal_error_ratio, rel=0.02)
    assert whole.fixed_focal_error_ratio > 1.05  # the refit is decisive, so the comparison means something
    assert sub.focal_perturb_focal_change < 0.01 and whole.focal_perturb_focal_change < 0.01


def test_a_small_model_is_checked_whole():
    model = _noisy_model(300)
    assert model.compute_num_observations() <= refine.MAX_COMPARED_OBSERVATIONS
    assert refine.point_subset(model, SfmOptions(), refine_focal=True, distortion=False) is model


def test_one_subset_per_model_is_shared_by_the_twin_comparison_checks_and_cut_refit():
    model = _noisy_model(2600)
    opts = SfmOptions(num_threads=2)
    subsets = refine.PointSubsets(opts, refine_focal=True, distortion=False)
    subset = subsets(model)
    assert subset is not model and subsets(model) is subset  # built once
    other = pycolmap.Reconstruction(model)
    assert subsets(other) is not subset  # a model of its own, told apart by identity
    assert sorted(subsets(other).point3D_ids()) == sorted(subset.point3D_ids())
    alone = checks.camera_checks(model, _camera(), opts, 1.0, QAOptions())
    shared = checks.camera_checks(model, _camera(), opts, 1.0, QAOptions(), subsets)
    assert shared.num_observations == alone.num_observations == int(subset.compute_num_observations())
    assert shared.fixed_focal_error_ratio == pytest.approx(alone.fixed_focal_error_ratio, rel=1e-6)
    chosen, ratio = refine.better_of_twins(model, opts, True, False, subsets)
    assert chosen is model and ratio > 1.0
    names = sorted(image.name for image in model.images.values())
    kept = names[: len(names) - 3]
    assert checks.cut_refit_change_deg(model, kept, opts, True, False, subsets) == pytest.approx(
        checks.cut_refit_change_deg(model, kept, opts, True, False), abs=1e-6)
    assert subsets(model) is subset and len(subsets._built) == 2
