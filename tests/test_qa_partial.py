"""QA of partial registrations and of cameras the images do not pin down, on rotation sequences
with known geometry (no SfM): what ships, what is rejected, and which statistic says so."""

import numpy as np
import pytest

from acciturn_data import so3
from builders.qa import CameraChecks, CameraFit, QAOptions, camera_reason, check, geometry_stats


def _turn(frames, deg_per_frame=6.0, elevation=20.0):
    az = np.asarray(frames, dtype=np.float64) * deg_per_frame
    return so3.euler_to_matrix(az, np.full(len(az), elevation), np.zeros(len(az)), degrees=True)


def test_a_consistent_partial_clip_that_spans_enough_ships():
    frames = np.arange(5, 30)  # 25 of 60 frames, 144 degrees of turn
    reason, stats = check(len(frames), 60, 0.5, _turn(frames), frame_indices=frames)
    assert reason is None, reason
    assert stats["registered_share"] < 0.5 and stats["turn_span_deg"] == pytest.approx(144.0, abs=1e-6)
    assert stats["turn_path_ratio"] == pytest.approx(1.0, abs=1e-6)


def test_a_partial_clip_that_spans_too_little_is_rejected_naming_the_statistic():
    frames = np.arange(5, 17)  # 66 degrees
    reason, stats = check(len(frames), 60, 0.5, _turn(frames), frame_indices=frames)
    assert "span a turn of 66°" in reason and stats["failed_check"] == "turn_span_deg"
    assert check(len(frames), 60, 0.5, _turn(frames), QAOptions(min_partial_turn_deg=60), frame_indices=frames)[0] is None


def test_frames_on_both_sides_of_a_gap_are_judged_per_frame():
    frames = np.concatenate([np.arange(0, 12), np.arange(40, 60)])  # a gap of 29 frames (174 degrees)
    reason, stats = check(len(frames), 60, 0.5, _turn(frames), frame_indices=frames)
    assert reason is None, reason
    assert stats["median_step_deg"] == pytest.approx(6.0) and stats["max_step_deg"] == pytest.approx(6.0)
    # the same rotations read as consecutive frames would contain a 168-degree jump
    assert "rotation step of 174.0°" in check(len(frames), len(frames), 0.5, _turn(frames))[0]


def test_a_reconstruction_that_folds_back_is_rejected_by_the_path_ratio():
    # 6 degrees per frame about one axis, but the turn reverses halfway: every step, the axis and
    # the halves look fine; the relative angle stops growing with frame distance
    az = np.concatenate([np.arange(0, 20) * 6.0, 120.0 - np.arange(1, 21) * 6.0])
    R = so3.euler_to_matrix(az, np.full(len(az), 20.0), np.zeros(len(az)), degrees=True)
    reason, stats = check(len(az), len(az), 0.5, R)
    assert stats["axis_consistency"] > 0.99 and stats["step_outlier_share"] <= QAOptions().max_step_outlier_share
    assert stats["turn_path_ratio"] < 0.5 and stats["failed_check"] == "turn_path_ratio"
    assert "does not grow with frame distance" in reason
    assert geometry_stats(_turn(np.arange(40)))["turn_path_ratio"] == pytest.approx(1.0, abs=1e-9)


def _fit(**checks):
    return CameraFit(False, 80.0, CameraChecks(**{"fov_deg": 45.0, "turn_per_frame_deg": 3.0, **checks}))


def test_a_collapsed_pinhole_focal_is_rejected_but_a_radial_camera_may_be_wide():
    assert "implausible field of view 116.0°" in camera_reason(_fit(fov_deg=116.0))
    assert camera_reason(_fit(fov_deg=99.0)) is None
    radial = _fit(fov_deg=116.0)
    radial.distortion = True
    assert camera_reason(radial) is None


def test_a_fixed_focal_refit_that_explains_the_images_as_well_is_ambiguity():
    ambiguous = _fit(fixed_focal_px=120.0, fixed_focal_error_ratio=1.001, fixed_focal_turn_change=0.06)
    assert "do not determine the rotations" in camera_reason(ambiguous)
    R = _turn(np.arange(30), 3.0)
    reason, stats = check(30, 30, 0.5, R, camera=ambiguous)
    assert stats["failed_check"] == "fixed_focal_error_ratio"
    # a clearly worse refit, or one that turns the clip the same, is no evidence
    assert camera_reason(_fit(fixed_focal_px=120.0, fixed_focal_error_ratio=1.013, fixed_focal_turn_change=0.06)) is None
    assert camera_reason(_fit(fixed_focal_px=120.0, fixed_focal_error_ratio=1.001, fixed_focal_turn_change=0.01)) is None
