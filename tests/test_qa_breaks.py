"""A real SfM chain break through ``acciturn build`` (K withheld): a procedural car of the
synthetic-cars recipe whose model, under COLMAP's squared loss, joins two right runs of poses by a
wrong relative pose (a 26° step among 4.4° ones, which every other check passes: before the cut
the clip shipped at a 6.8° median error). The build cuts the clip at the break and ships the
larger run as a partial clip, counted in the clip's result, its video row and the build report.
With the default robust last bundle adjustment the same clip has no break and ships whole."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from acciturn_data import so3  # noqa: E402
from builders.build import build  # noqa: E402
from builders.qa import CameraFit, QAOptions, judge  # noqa: E402

# car_0017 of the synthetic-cars recipe (generator seed 0, 36 instances of 48 frames at 224 px)
CAR = {"clip_id": "car_0017_562590", "mesh": "car:562590", "texture": "instance",
       "background": "photo:stereo_motorcycle:497604660", "frames": 48, "deg_per_frame": 4.7928,
       "start_azimuth": -161.0, "elevation": 24.68, "wobble": 1.47, "motion": "roundabout", "image_size": 224,
       "fov_deg": 43.05, "distance": 6.0368, "travel": 1.6, "blur": 0.0, "noise": 4.83, "jpeg_quality": 79,
       "seed": 198286026, "category": "car", "radius": 0.778, "heading": 90.0, "split": "train"}


# car_0005 of the seed-1 recipe: under the robust loss, mapped with 10 wrong frames whose cut
# leaves 38 frames 5.5° off, held there by the cut frames (the focal 0.79x the truth)
HELD_CAR = {"clip_id": "car_0005_644056", "mesh": "car:644056", "texture": "instance",
            "background": "photo:coffee:696567832", "frames": 48, "deg_per_frame": -5.2624, "start_azimuth": -68.01,
            "elevation": 18.15, "wobble": 1.64, "motion": "roundabout", "image_size": 224, "fov_deg": 41.89,
            "distance": 5.653, "travel": 1.6, "blur": 0.63, "noise": 2.33, "jpeg_quality": 79, "seed": 535716980,
            "category": "car", "radius": 0.885, "heading": -90.0, "split": "train"}


def _build(root, car=CAR, **sfm):
    recipe = root / "recipe.json"
    recipe.write_text(json.dumps({
        "name": "break", "version": "0.1.0", "license": "CC0-1.0", "intrinsics": "withheld", "synthetic": [car],
        "config": {"segmenter": "static-background", "crop_size": 224,
                   "sfm": {"features": "sift", "overlap": 10, "num_threads": 1, **sfm}}}))
    rel = build(str(recipe), root / "out", workers=1)
    result = json.loads((root / "out.work" / car["clip_id"] / "result.json").read_text())
    report = json.loads((root / "out.work" / "report" / "build_report.json").read_text())
    return rel, result, report


@pytest.fixture(scope="module")
def broken_build(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("break"), robust_loss_px=0.0)  # COLMAP's squared loss: the break


def test_the_robust_last_adjustment_removes_the_break(tmp_path):
    _, r, _ = _build(tmp_path)
    assert r["status"] == "ok", r["reason"]
    assert r["qa"]["break_steps"] == 0 and r["frames_inconsistent"] == 0 and len(r["frames"]) == 48, r["qa"]
    assert "cut_refit_change_deg" not in r["camera"]["checks"]  # nothing cut, nothing measured
    assert r["gt_error_deg"]["median"] <= 3.0, r["gt_error_deg"]
    # benchmarks/score_build.py scores the same build against the renders' truth
    spec = importlib.util.spec_from_file_location("score_build", Path(__file__).parents[1] / "benchmarks" / "score_build.py")
    score_build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(score_build)
    s = score_build.score(tmp_path / "out.work")
    assert (s["clips"], s["shipped"], s["rejected"]) == (1, 1, [])
    assert s["frames_right"] + s["frames_off"] == 48 and s["frames_right"] >= 44, s
    assert s["median_clip_error_deg"] == pytest.approx(r["gt_error_deg"]["median"]) and s["shipped_above_5deg"] == []
    assert abs(s["fov_bias_deg"]["mean"]) < 10.0 and s["sfm_s_per_100_frames"]["median"] > 0


def test_the_clip_is_cut_at_the_break_and_the_larger_run_ships_right(broken_build):
    _, r, _ = broken_build
    assert r["status"] == "ok", r["reason"]
    assert r["qa"]["break_steps"] >= 1 and r["qa"]["max_step_residual_deg"] > 15.0, r["qa"]
    cut = r["frames_inconsistent"]
    assert 0 < cut <= 24 and r["dropped"]["separated by a rotation break"] == cut
    assert len(r["frames"]) == 48 - r["frames_unregistered"] - cut
    assert r["gt_error_deg"]["median"] <= 5.0, r["gt_error_deg"]
    # the shipped frames are one run without a break: consecutive frame numbers, and no step
    # differs from the clip's turn per frame the way the break did
    idx = [f["frame_index"] for f in r["frames"]]
    assert idx == list(range(idx[0], idx[0] + len(idx)))
    R = np.asarray([f["R_sfm"] for f in r["frames"]])
    assert so3.angle_of(so3.relative(R[1:], R[:-1])).max() < 3 * r["qa"]["median_step_deg"]
    # both runs are right: the kept one, adjusted without the cut frames, stays where it was
    moved = r["camera"]["checks"]["cut_refit_change_deg"]
    assert 0.0 < moved <= QAOptions().max_cut_refit_change_deg and r["qa"]["cut_refit_change_deg"] == moved


def test_a_stricter_limit_on_the_kept_frames_moving_rejects_the_cut_clip_naming_it(broken_build):
    _, r, _ = broken_build
    R = np.asarray([f["R_sfm"] for f in r["frames"]])
    idx = np.asarray([f["frame_index"] for f in r["frames"]])
    strict = QAOptions(max_cut_refit_change_deg=r["camera"]["checks"]["cut_refit_change_deg"] / 2)
    verdict = judge(R, idx, 48, r["qa"]["mean_reproj_error_px"], strict, CameraFit.from_record(r["camera"]))
    assert verdict.stats["failed_check"] == "cut_refit_change_deg"
    assert "depend on the frames cut at breaks" in verdict.reason


@pytest.mark.slow
def test_a_cut_clip_held_in_place_by_its_wrong_frames_is_rejected(tmp_path):
    import acciturn_data

    rel, r, _ = _build(tmp_path, car=HELD_CAR)
    assert r["frames_inconsistent"] > 0 and r["status"] == "rejected", (r["status"], r["gt_error_deg"])
    assert r["qa"]["failed_check"] == "cut_refit_change_deg", r["reason"]
    assert r["camera"]["checks"]["cut_refit_change_deg"] > QAOptions().max_cut_refit_change_deg
    (row,) = acciturn_data.open_release(rel).videos.to_pylist()
    assert row["status"] == "rejected" and row["qa_failed_check"] == "cut_refit_change_deg"


def test_the_cut_frames_are_counted_in_the_video_row_and_the_report(broken_build):
    import acciturn_data

    rel, r, report = broken_build
    (row,) = acciturn_data.open_release(rel).videos.to_pylist()
    assert row["frames_inconsistent"] == r["frames_inconsistent"] and row["num_samples"] == len(r["frames"])
    assert row["qa_fixed_focal_chi2"] == pytest.approx(r["qa"]["fixed_focal_chi2"])
    assert report["partial"]["clips_ok"] == 1 and report["partial"]["frames_inconsistent"] == r["frames_inconsistent"]
