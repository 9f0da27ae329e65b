"""The builders' and the evaluator's shared helpers: one implementation each, used by every caller."""

import math

import numpy as np
import pytest

from acciturn_data import so3
from acciturn_data.eval.metrics import by_azimuth, relative_pair_errors_deg, relative_pairs
from builders import corrupt, qa, report, sfm, synthetic
from builders.intrinsics import focal_from_fov, intrinsics_from_fov


def _turntable(step_deg, n, axis=(0.0, 0.0, 1.0)):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    return so3.matrix_from_axis_angle(np.radians(step_deg) * np.arange(n)[:, None] * axis)


def test_sign_aligned_flips_rows_to_the_longest_and_zeroes_orthogonal_ones():
    v = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -3.0], [0.0, 0.0, 2.0], [1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(qa.sign_aligned(v), [[0, 0, -1.0], [0, 0, -3.0], [0, 0, -2.0], [0, 0, 0]])


def test_one_turn_per_frame_for_sfm_and_qa():
    assert sfm.checks.per_frame_turn_deg is qa.per_frame_turn_deg
    R = _turntable(4.0, 12)
    R[5] = R[5] @ so3.rot_x(np.radians(20.0))  # one bad frame: the median ignores it
    assert qa.per_frame_turn_deg(R) == pytest.approx(4.0, abs=1e-9)
    assert qa.geometry_stats(R)["median_step_deg"] == qa.per_frame_turn_deg(R)
    assert qa.per_frame_turn_deg(R[:1]) == 0.0 and qa.per_frame_turn_deg(R[:0]) == 0.0


def test_turn_axis_users_agree_on_a_flipped_axis_sign():
    """A clip turning backwards half the time still has one axis (sign-aligned, not cancelled)."""
    axis = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    angles = np.radians(np.r_[np.arange(0, 60, 3.0), np.arange(60, 20, -2.0)])
    R = so3.matrix_from_axis_angle(angles[:, None] * axis)  # cam_from_world, world = object
    assert abs(corrupt.turn_axis(R) @ axis) == pytest.approx(1.0, abs=1e-9)
    assert qa.geometry_stats(R)["axis_consistency"] == pytest.approx(1.0, abs=1e-9)
    az, el = report.turntable_angles(R)
    assert np.ptp(az) == pytest.approx(60.0, abs=1e-6) and np.ptp(el) < 1e-6


@pytest.mark.parametrize("fov", [40.0, 87.5, 94.25])  # 87.5° and 94.25°: math.tan and np.tan differ in the last bit
def test_one_field_of_view_formula_for_priors_and_renders(fov):
    size = 256
    f = size / 2 / np.tan(np.radians(fov) / 2)
    assert focal_from_fov(size, fov) == f
    np.testing.assert_array_equal(synthetic.intrinsics(size, fov), intrinsics_from_fov(size, size, fov))
    assert synthetic.intrinsics(size, fov)[0, 0] == f and synthetic.intrinsics(size, fov)[1, 2] == size / 2
    assert math.degrees(2 * math.atan(size / 2 / f)) == pytest.approx(fov, abs=1e-9)


def test_relative_pairs_group_clips_that_are_not_contiguous():
    groups = np.array(["b", "a", "b", "a", "b", "c"])
    np.testing.assert_array_equal(relative_pairs(groups), [[0, 2], [0, 4], [2, 4], [1, 3]])
    R = _turntable(10.0, 6)
    wrong = R.copy()
    wrong[4] = wrong[4] @ so3.rot_z(np.radians(5.0))
    err = relative_pair_errors_deg(wrong, R, groups)
    np.testing.assert_allclose(err, [0.0, 5.0, 5.0, 0.0], atol=1e-6)


def test_azimuth_bins_wrap_angles():
    rows = by_azimuth(np.array([1.0, 2.0, 3.0]), np.array([190.0, -170.0, 540.0]), bins=4)
    assert [r["n"] for r in rows] == [3, 0, 0, 0]  # 190 ≡ -170, 540 ≡ -180


def _results(trained):
    h = {"acc_at_30": 0.5, "median_deg": 20.0, "n": 3, "errors": [1.0, 25.0, 40.0],
         "azimuth_true": [0.0, 10.0, 20.0], "azimuth_pred": [1.0, 11.0, 25.0]}
    results = {"stage1": {"heldout": h}, "stage2-none": {"heldout": dict(h, acc_at_30=0.75), "val": {"acc_at_30": 0.6,
                                                                                                     "median_deg": 9.0}}}
    done = {"stage1": {"s": 12.4}, "stage2-none": {"s": 7.6, "train_clips": 3} if trained else {}}
    return results, done


@pytest.mark.parametrize("trained", [True, False])
def test_experiment_report_table_and_plots(tmp_path, trained):
    from builders.experiment_report import write_report

    results, done = _results(trained)
    clips = [{"split": "train", "corruption": None, "cali_err_deg": 2.0, "sfm_err_vs_gt_deg": 1.0},
             {"split": "train", "corruption": "flip", "cali_err_deg": 40.0, "sfm_err_vs_gt_deg": 90.0},
             {"split": "val", "corruption": None, "cali_err_deg": 3.0, "sfm_err_vs_gt_deg": 1.0}]
    rep = write_report(tmp_path, {"size": "tiny", "thresholds": [None, 30.0, 15.0, 7.0]}, done, results, clips, None,
                       [{"status": "ok"}] * 3)
    assert rep["plots"] == ["error_cdf.png", "acc_vs_max_cali_err.png", "cali_err_hist.png", "azimuth.png"]
    for png in rep["plots"]:
        assert (tmp_path / png).stat().st_size > 1000
    md = (tmp_path / "report.md").read_text().splitlines()
    assert "| stage1 | – | all | – | – | 50.0% | 20.0° | 12 |" in md
    row = ("| stage2-none | none | 3 | 60.0% | 9.0° | 75.0% | 20.0° | 8 |" if trained else
           "| stage2-none | none | | 60.0% | 9.0° | 75.0% | 20.0° | |")
    assert row in md, md
    assert rep["measured"]["cali_err_auroc_injected"] == 1.0
