"""QA of partial registrations and of cameras the images do not pin down, on rotation sequences
with known geometry (no SfM): what ships, what is rejected, and which statistic says so."""

import numpy as np
import pytest

from acciturn_data import so3
from builders.qa import CameraChecks, CameraFit, QAOptions, camera_reason, check, consistent_frames, geometry_stats, judge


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
    # the hard-case bottle: 887 observations, the refit 1.00033x the model's error (chi2 1.2)
    ambiguous = _fit(fixed_focal_px=120.0, fixed_focal_error_ratio=1.00033, fixed_focal_turn_change=0.06,
                     num_observations=887)
    assert "do not determine the rotations" in camera_reason(ambiguous)
    R = _turn(np.arange(30), 3.0)
    reason, stats = check(30, 30, 0.5, R, camera=ambiguous)
    assert stats["failed_check"] == "fixed_focal_chi2" and stats["fixed_focal_chi2"] == pytest.approx(1.17, abs=0.01)
    # a clearly worse refit, or one that turns the clip the same, is no evidence
    assert camera_reason(_fit(fixed_focal_px=120.0, fixed_focal_error_ratio=1.013, fixed_focal_turn_change=0.06,
                              num_observations=887)) is None
    assert camera_reason(_fit(fixed_focal_px=120.0, fixed_focal_error_ratio=1.00033, fixed_focal_turn_change=0.01,
                              num_observations=887)) is None
    # a refit that fits better still explains the images as well
    better = _fit(fixed_focal_px=120.0, fixed_focal_error_ratio=0.999, fixed_focal_turn_change=0.06, num_observations=887)
    assert better.checks.fixed_focal_chi2 == 0.0 and "do not determine the rotations" in camera_reason(better)


def test_the_same_error_ratio_is_decisive_over_many_observations_and_noise_over_few():
    # synthetic car_0021: a right clip (2.1 degrees) whose refit is 1.0044x over 1621 observations
    assert camera_reason(_fit(fixed_focal_px=120.0, fixed_focal_error_ratio=1.0044, fixed_focal_turn_change=0.052,
                              num_observations=1621)) is None
    assert "χ² 5.3" in camera_reason(_fit(fixed_focal_px=120.0, fixed_focal_error_ratio=1.0044,
                                          fixed_focal_turn_change=0.052, num_observations=300))
    # without the observation count the statistic is not measured and judges nothing
    assert _fit(fixed_focal_error_ratio=1.0001, fixed_focal_turn_change=0.2).checks.fixed_focal_chi2 is None


def _jittered_turn(n, deg_per_frame, jitter_deg, seed=0):
    """A turn about one axis with every pose rotated by independent noise of ``jitter_deg`` (rms
    per axis), as SfM poses of a small, weakly textured object come out."""
    rng = np.random.default_rng(seed)
    noise = so3.matrix_from_axis_angle(np.radians(rng.normal(0.0, jitter_deg, size=(n, 3))))
    return noise @ _turn(np.arange(n), deg_per_frame)


def test_pose_jitter_does_not_read_as_a_folded_reconstruction():
    # 4.5 degrees per frame with 1.2 degrees of jitter per pose: each step's angle carries the
    # jitter of two poses, so summed steps overstate the turn; chords of about 20 degrees do not
    R = _jittered_turn(48, 4.5, 1.2)
    stats = geometry_stats(R)
    assert stats["turn_path_ratio"] >= QAOptions().min_turn_path_ratio
    single_steps = geometry_stats(R, QAOptions(path_ratio_chord_deg=0.0))["turn_path_ratio"]
    assert single_steps < QAOptions().min_turn_path_ratio < stats["turn_path_ratio"], single_steps
    assert check(48, 48, 0.5, R)[0] is None


def _broken_turn(n, deg_per_frame, at, offset_deg):
    """A turn whose poses from frame ``at`` on are all turned by a further ``offset_deg`` about the
    camera's x axis: two right runs of poses joined by a wrong relative pose."""
    R = _turn(np.arange(n), deg_per_frame)
    R[at:] = so3.rot_x(np.full(n - at, np.radians(offset_deg))) @ R[at:]
    return R


def test_a_rotation_break_cuts_the_clip_and_the_larger_run_ships():
    R = _broken_turn(48, 4.5, 14, 26.0)  # the synthetic car_0017: a 26-degree break after frame 13
    keep, stats = consistent_frames(R)
    assert keep.tolist() == [False] * 14 + [True] * 34
    assert stats["break_steps"] == 1 and stats["frames_inconsistent"] == 14
    assert stats["max_step_residual_deg"] > 20.0
    # judged whole, the clip passes every check (one step among 47 is no outlier share, 26 < 36)
    assert check(48, 48, 0.5, R)[0] is None
    reason, qa = check(int(keep.sum()), 48, 0.5, R[keep], frame_indices=np.flatnonzero(keep))
    assert reason is None and qa["turn_span_deg"] == pytest.approx(33 * 4.5, abs=1e-6)


def test_one_misregistered_frame_is_dropped_and_the_run_goes_on_across_it():
    R = _turn(np.arange(40), 5.0)
    R[20] = so3.rot_x(np.radians(30.0)) @ R[20]
    keep, stats = consistent_frames(R)
    assert np.flatnonzero(~keep).tolist() == [20] and stats["break_steps"] == 2
    reason, qa = check(int(keep.sum()), 40, 0.5, R[keep], frame_indices=np.flatnonzero(keep))
    assert reason is None and qa["median_step_deg"] == pytest.approx(5.0)


def test_smooth_turns_keep_every_frame():
    for R in (_jittered_turn(48, 4.5, 1.0), _turn(np.arange(30), 12.0), _turn(np.arange(30), 0.0)):
        keep, stats = consistent_frames(R)
        assert keep.all() and stats["break_steps"] == 0
    # a turn that speeds up smoothly from 2 to 9 degrees per frame is motion, not a break
    az = np.cumsum(np.linspace(2.0, 9.0, 40))
    R = so3.euler_to_matrix(az, np.full(40, 20.0), np.zeros(40), degrees=True)
    assert consistent_frames(R)[0].all()
    # frames on both sides of a registration gap are judged per frame
    frames = np.concatenate([np.arange(0, 12), np.arange(40, 60)])
    assert consistent_frames(_turn(frames), frames)[0].all()


def test_a_run_cut_too_short_is_rejected_as_a_partial_clip():
    R = _broken_turn(40, 6.0, 18, 40.0)  # runs of 18 and 22 frames: 102 and 126 degrees
    keep, _ = consistent_frames(R)
    assert keep.sum() == 22
    assert check(int(keep.sum()), 40, 0.5, R[keep], frame_indices=np.flatnonzero(keep))[0] is None
    R = _broken_turn(40, 3.0, 18, 40.0)  # 3 degrees per frame: the larger run spans 63 degrees
    keep, _ = consistent_frames(R)
    reason, qa = check(int(keep.sum()), 40, 0.5, R[keep], frame_indices=np.flatnonzero(keep))
    assert qa["failed_check"] == "turn_span_deg" and "in one consistent run" in reason


def test_a_break_across_a_registration_gap_is_one_angle_not_one_per_frame():
    # frames 0-19 and 22-47 registered, the second run turned a further 26 degrees: a wrong
    # relative pose across a 3-frame gap is still 26 degrees, not 26 / 3 per frame
    frames = np.concatenate([np.arange(0, 20), np.arange(22, 48)])
    R = _turn(frames, 4.5)
    R[20:] = so3.rot_x(np.full(len(frames) - 20, np.radians(26.0))) @ R[20:]
    keep, stats = consistent_frames(R, frames)
    assert stats["break_steps"] == 1 and np.flatnonzero(~keep).tolist() == list(range(20))
    # the same gap without the offset is no break
    assert consistent_frames(_turn(frames, 4.5), frames)[0].all()


@pytest.mark.parametrize("bad", [1, 2, 3])
def test_a_few_misregistered_frames_in_a_row_are_dropped_alone(bad):
    R = _turn(np.arange(40), 5.0)
    R[20:20 + bad] = so3.rot_x(np.full(bad, np.radians(30.0))) @ R[20:20 + bad]
    keep, _ = consistent_frames(R)
    assert np.flatnonzero(~keep).tolist() == list(range(20, 20 + bad))


def test_frames_between_two_different_breaks_are_not_bridged():
    # frame 20 off by 30 degrees and every frame after it by 60: the step from frame 19 to 21
    # does not fit, so the clip is cut there and the larger side (frames 0-19) is kept
    R = _turn(np.arange(40), 5.0)
    R[20] = so3.rot_x(np.radians(30.0)) @ R[20]
    R[21:] = so3.rot_x(np.full(19, np.radians(60.0))) @ R[21:]
    keep, stats = consistent_frames(R)
    assert keep.tolist() == [True] * 20 + [False] * 20 and stats["break_steps"] == 2


def test_a_bad_frame_in_a_short_clip_does_not_raise_its_own_tolerance():
    R = _turn(np.arange(5), 5.0)
    R[2] = so3.rot_x(np.radians(40.0)) @ R[2]
    keep, _ = consistent_frames(R)
    assert np.flatnonzero(~keep).tolist() == [2]


def test_a_step_with_no_judged_neighbour_is_not_judged():
    # frames 70 and 71 are one step apart, but every step within five of theirs spans more than
    # max_step_gap frames: nothing to compare the step with, so it is no break
    frames = np.concatenate([np.arange(0, 20), [30, 40, 50, 60, 70, 71]])
    keep, stats = consistent_frames(_turn(frames, 3.0), frames)
    assert keep.all() and stats["break_steps"] == 0 and np.isfinite(stats["max_step_residual_deg"])
    # the same step among judged neighbours is judged: turned 30 degrees off, it breaks
    frames = np.arange(0, 30)
    R = _turn(frames, 3.0)
    R[29] = so3.rot_x(np.radians(30.0)) @ R[29]
    keep, stats = consistent_frames(R, frames)
    assert np.flatnonzero(~keep).tolist() == [29] and stats["break_steps"] == 1


def _rate_change_turn(n, before_deg, after_deg, at, jitter_deg=0.0, seed=0):
    """A turn of ``before_deg`` per frame up to frame ``at``, then ``after_deg`` per frame, each
    pose jittered by ``jitter_deg`` (standard deviation per axis)."""
    rates = np.where(np.arange(1, n) <= at, before_deg, after_deg)
    R = so3.euler_to_matrix(np.concatenate([[0.0], np.cumsum(rates)]), np.full(n, 20.0), np.zeros(n), degrees=True)
    noise = so3.matrix_from_axis_angle(np.radians(np.random.default_rng(seed).normal(0.0, jitter_deg, size=(n, 3))))
    return noise @ R


def test_a_turn_whose_rate_halves_from_one_step_on_is_cut_and_the_larger_run_ships():
    # synthetic car_0021: 33 frames at the true 6.4 degrees per frame, then a model turning at
    # half the rate; no single step is out of line with its neighbours
    R = _rate_change_turn(48, 6.4, 3.0, 32, jitter_deg=0.3)
    keep, stats = consistent_frames(R)
    assert stats["break_steps"] == 1 and stats["max_rate_ratio"] > QAOptions().break_rate_ratio
    assert stats["max_step_residual_deg"] < QAOptions().break_step_deg  # the residual test alone passes it
    assert keep[:32].all() and not keep[34:].any(), np.flatnonzero(keep)  # cut at the change
    reason, qa = check(int(keep.sum()), 48, 0.5, R[keep], frame_indices=np.flatnonzero(keep))
    assert reason is None and qa["median_step_deg"] == pytest.approx(6.4, abs=0.3)
    # the same clip judged whole passes every check: its halves differ by x2.1, inside the x3 allowed
    assert check(48, 48, 0.5, R)[0] is None
    # with the rate test switched off the clip stays whole
    assert consistent_frames(R, opts=QAOptions(break_rate_ratio=float("inf")))[0].all()


@pytest.mark.parametrize("before, after", [(6.0, 4.0), (3.0, 5.5)])
def test_a_change_of_speed_within_the_rate_ratio_is_motion_not_a_break(before, after):
    R = _rate_change_turn(48, before, after, 24, jitter_deg=0.3)
    keep, stats = consistent_frames(R)
    assert keep.all() and stats["break_steps"] == 0 and 1.3 < stats["max_rate_ratio"] < 2.0, stats


def test_a_still_clip_has_no_rate_jumps():
    R = _jittered_turn(48, 0.0, 0.1)  # steps of pure noise (about 0.25 degrees): their ratios mean nothing
    keep, stats = consistent_frames(R)
    assert keep.all() and stats["max_rate_ratio"] == 1.0


def _stopping_turn(n, deg_per_frame, stop_at, stop_frames, jitter_deg=0.3, seed=0):
    """``(R, motion_px)``: a turn of ``deg_per_frame`` that stands still for ``stop_frames``
    frames from frame ``stop_at`` on (a car yielding at a roundabout), each pose jittered by
    ``jitter_deg``; the images' motion as :func:`_image_motion` of the true turn."""
    rates = np.full(n - 1, deg_per_frame)
    rates[stop_at:stop_at + stop_frames] = 0.0
    R = so3.euler_to_matrix(np.concatenate([[0.0], np.cumsum(rates)]), np.full(n, 20.0), np.zeros(n), degrees=True)
    rng = np.random.default_rng(seed)
    noise = so3.matrix_from_axis_angle(np.radians(rng.normal(0.0, jitter_deg, size=(n, 3))))
    return noise @ R, _image_motion(rates, rng)


def _image_motion(true_rates_deg, rng, px_per_deg=2.0, window=30):
    """The images' motion ``(K, window)`` of a clip whose object truly turned ``true_rates_deg``
    per step: from frame ``k - 1 - d`` to ``k``, 2 px per degree turned between them plus 0.2 px
    of keypoint noise; NaN before the first frame and past 60 degrees (no point seen in both)."""
    turned = np.concatenate([[0.0], np.cumsum(true_rates_deg)])
    k, d = np.meshgrid(np.arange(len(turned)), np.arange(window), indexing="ij")
    before = k - 1 - d
    angle = np.abs(turned[k] - turned[np.maximum(before, 0)])
    motion = px_per_deg * angle + np.abs(rng.normal(0.0, 0.2, angle.shape))
    return np.where((before >= 0) & (angle <= 60.0), motion, np.nan)


@pytest.mark.parametrize("deg_per_frame", [3.0, 5.0])
@pytest.mark.parametrize("stop_frames", [3, 10, 20])
def test_an_object_that_stops_and_turns_on_ships_whole(deg_per_frame, stop_frames):
    # the stop's steps measure only the jitter: they are neither a change of the rate nor part of
    # the turn per frame, the halves' rates, the span or the path
    n = 40 + stop_frames
    R, motion = _stopping_turn(n, deg_per_frame, 18, stop_frames)
    verdict = judge(R, np.arange(n), n, 0.5, motion_px=motion)
    assert verdict.keep.all() and verdict.stats["break_steps"] == 0 and verdict.stats["max_rate_ratio"] < 1.5, verdict.stats
    assert verdict.reason is None, verdict.reason
    qa = verdict.stats
    assert qa["median_step_deg"] == pytest.approx(deg_per_frame, rel=0.1)
    assert qa["turn_span_deg"] == pytest.approx(deg_per_frame * 39, rel=0.1)
    assert stop_frames - 1 <= qa["still_steps"] <= stop_frames + 1


def test_a_stop_is_time_without_a_turn_not_a_change_of_rate_nor_a_fold():
    R, motion = _stopping_turn(60, 3.0, 18, 20)
    still = geometry_stats(R, motion_px=motion)
    # without the images' motion no step is still: the stop's jitter reads as a rate jump, a fold
    # and wandering axes (as with the share at 0)
    for moving in (geometry_stats(R), geometry_stats(R, QAOptions(still_step_share=0.0), motion_px=motion)):
        assert moving["still_steps"] == 0 and still["still_steps"] >= 18
        assert moving["turn_path_ratio"] < QAOptions().min_turn_path_ratio < still["turn_path_ratio"]
        assert moving["axis_consistency"] < still["axis_consistency"]
    assert not consistent_frames(R)[0].all() and consistent_frames(R, motion_px=motion)[0].all()
    assert judge(R, np.arange(60), 60, 0.5).reason is not None and judge(R, np.arange(60), 60, 0.5, motion_px=motion).reason is None


@pytest.mark.parametrize("slow_deg, at", [(0.3, 24), (0.6, 32), (1.0, 40)])
def test_a_far_side_that_collapses_while_the_images_move_is_no_stop(slow_deg, at):
    # the model's poses from frame `at` on turn at a fifth of the rate or less while the object
    # turns on at 5 degrees per frame: by the rotations alone a stop, by the images a wrong model
    R = _rate_change_turn(48, 5.0, slow_deg, at, jitter_deg=0.3)
    motion = _image_motion(np.full(47, 5.0), np.random.default_rng(1))
    verdict = judge(R, np.arange(48), 48, 0.5, motion_px=motion)
    assert verdict.stats["still_steps"] == 0 and verdict.stats["break_steps"] == 1
    assert verdict.keep[:at].all() and not verdict.keep[at + 2:].any(), np.flatnonzero(verdict.keep)
    # poses and images that both hold still are a stop: the frames ship whole; poses and images
    # that creep on together add up to a turn over the run, and are no stop
    rates = np.where(np.arange(1, 48) <= at, 5.0, slow_deg)
    held = _rate_change_turn(48, 5.0, 0.0, at, jitter_deg=0.3)
    assert judge(held, np.arange(48), 48, 0.5, motion_px=_image_motion(np.where(rates == 5.0, 5.0, 0.0), np.random.default_rng(1))).keep.all()
    assert judge(R, np.arange(48), 48, 0.5, motion_px=_image_motion(rates, np.random.default_rng(1))).stats["still_steps"] == 0


def _poses(rates, jitter_deg=0.3, seed=0):
    n = len(rates) + 1
    R = so3.euler_to_matrix(np.concatenate([[0.0], np.cumsum(rates)]), np.full(n, 20.0), np.zeros(n), degrees=True)
    return so3.matrix_from_axis_angle(np.radians(np.random.default_rng(seed).normal(0.0, jitter_deg, (n, 3)))) @ R


def test_a_model_frozen_while_its_images_creep_on_is_no_stop():
    # the model's last 17 poses hold one pose while the object turns on at 5 degrees per frame;
    # its weakly textured far side moves 1 px per frame in the images (a fifth of the turning
    # steps' 10 px): every step looks still, but the images add up to 17 px over the run
    R = _poses(np.r_[np.full(30, 5.0), np.zeros(17)])
    creeping = _image_motion(np.r_[np.full(30, 5.0), np.full(17, 0.5)], np.random.default_rng(1))
    verdict = judge(R, np.arange(48), 48, 0.5, motion_px=creeping)
    assert verdict.stats["still_steps"] == 0 and verdict.keep[:30].all() and not verdict.keep[33:].any()


@pytest.mark.parametrize("drift_deg", [0.5, 1.0, 1.8])
def test_a_model_that_drifts_through_a_stop_is_cut_there(drift_deg):
    # the object stands still for 20 frames; the model's poses turn on by drift_deg per frame
    true = np.r_[np.full(18, 8.0), np.zeros(20), np.full(20, 8.0)]
    R = _poses(true + np.r_[np.zeros(18), np.full(20, drift_deg), np.zeros(20)])
    verdict = judge(R, np.arange(59), 59, 0.5, motion_px=_image_motion(true, np.random.default_rng(1)))
    assert verdict.stats.get("still_steps", 0) == 0 and not verdict.keep.all()
    # the same stop without the drift ships whole
    assert judge(_poses(true), np.arange(59), 59, 0.5, motion_px=_image_motion(true, np.random.default_rng(1))).keep.all()


def test_misregistered_frames_inside_a_stop_are_not_hidden_by_it():
    # every third frame of a 20-frame stop is 5 degrees off: its steps turn 5 degrees each way,
    # which the three-step chord would average away
    true = np.r_[np.full(18, 5.0), np.zeros(20), np.full(20, 5.0)]
    R = _poses(true)
    bad = np.arange(19, 38, 3)
    R[bad] = so3.rot_x(np.full(len(bad), np.radians(5.0))) @ R[bad]
    verdict = judge(R, np.arange(59), 59, 0.5, motion_px=_image_motion(true, np.random.default_rng(1)))
    assert verdict.reason is not None or not verdict.keep[bad].any(), verdict.stats


def test_the_images_motion_must_have_one_row_per_registered_frame():
    R, motion = _stopping_turn(50, 5.0, 18, 10)
    with pytest.raises(ValueError, match="one row per registered frame"):
        judge(R, np.arange(50), 50, 0.5, motion_px=motion[:-1])


def test_kept_frames_that_move_without_the_cut_ones_are_rejected_naming_the_statistic():
    # seed-1 synthetic car_0005 (K withheld): cut to 38 of 48 frames, 5.5° off; adjusted without
    # the 10 cut frames its kept ones moved by 2.7°; a right clip cut by one frame moved 0.2°
    moved = _fit(cut_refit_change_deg=2.7)
    assert "depend on the frames cut at breaks" in camera_reason(moved) and "2.7°" in camera_reason(moved)
    reason, stats = check(30, 30, 0.5, _turn(np.arange(30), 5.0), camera=moved)
    assert stats["failed_check"] == "cut_refit_change_deg" and stats["cut_refit_change_deg"] == 2.7
    assert camera_reason(_fit(cut_refit_change_deg=0.2)) is None
    assert camera_reason(moved, QAOptions(max_cut_refit_change_deg=3.0)) is None
    # a given camera is judged alike: the kept frames' dependence is not the focal's
    given = _fit(cut_refit_change_deg=2.7)
    given.given = True
    assert "depend on the frames cut at breaks" in camera_reason(given)
    # a given focal the images disagree with moves the kept frames too: the cause is named
    both = CameraFit(True, 80.0, CameraChecks(fov_deg=45.0, turn_per_frame_deg=3.0, given_focal_free_ratio=1.9,
                                              given_focal_free_turn_change=0.1, given_focal_free_error_gain=0.2,
                                              cut_refit_change_deg=4.8))
    assert "given intrinsics disagree" in camera_reason(both)
    # nothing cut: not measured, judges nothing
    assert _fit().checks.cut_refit_change_deg is None and camera_reason(_fit()) is None


def test_a_rotation_that_is_not_finite_is_named_not_judged():
    R, motion = _stopping_turn(50, 5.0, 18, 10)
    R[30] = np.nan
    for motion_px in (None, motion):
        with pytest.raises(ValueError, match="rotation 30 of 50"):
            judge(R, np.arange(50), 50, 0.5, motion_px=motion_px)
    with pytest.raises(ValueError, match="rotation 30 of 50"):
        check(50, 50, 0.5, R)
