"""Two ways a mapping with the given (true) camera goes wrong on the nearly orthographic views of
a small car, and what the SfM stage does about them; procedural cars of the synthetic-cars recipe
(generator seed 0, 36 instances of 48 frames at 224 px), K given, through ``acciturn build``.

* ``car_0030`` maps depth-reversed (turning the other way, 80° off); its depth-reversed twin
  (``builders.sfm.refine.better_of_twins``) fits the images better and ships.
* ``car_0005`` maps into a model QA rejects; mapped again with the focal free and brought back to
  the given focal (``builders.sfm.run._given_focal_freed``), it ships right."""

import json

import numpy as np
import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from builders.build import build  # noqa: E402

CAR_0030 = {"clip_id": "car_0030_351695", "mesh": "car:351695", "texture": "instance",
            "background": "photo:rocket:713033365", "frames": 48, "deg_per_frame": 5.2382, "start_azimuth": -103.33,
            "elevation": 20.42, "wobble": 0.51, "motion": "roundabout", "image_size": 224, "fov_deg": 43.9,
            "distance": 4.9996, "travel": 1.6, "blur": 0.11, "noise": 2.58, "jpeg_quality": 92, "seed": 831529071,
            "category": "car", "radius": 0.704, "heading": 90.0, "split": "train"}
CAR_0005 = {"clip_id": "car_0005_372641", "mesh": "car:372641", "texture": "instance",
            "background": "photo:cat:470348565", "frames": 48, "deg_per_frame": -5.4097, "start_azimuth": 171.99,
            "elevation": 28.69, "wobble": 1.37, "motion": "roundabout", "image_size": 224, "fov_deg": 43.82,
            "distance": 5.9193, "travel": 1.6, "blur": 0.26, "noise": 5.17, "jpeg_quality": 92, "seed": 983396966,
            "category": "car", "radius": 0.771, "heading": -90.0, "split": "train"}


def _build_given(root, car):
    recipe = root / "recipe.json"
    recipe.write_text(json.dumps({
        "name": "given", "version": "0.1.0", "license": "CC0-1.0", "synthetic": [car],
        "config": {"segmenter": "static-background", "crop_size": 224,
                   "sfm": {"features": "sift", "overlap": 10, "num_threads": 1}}}))
    build(str(recipe), root / "out", workers=1)
    r = json.loads((root / "out.work" / car["clip_id"] / "result.json").read_text())
    assert r["camera"]["given"] is True
    true_f = 112 / np.tan(np.radians(car["fov_deg"] / 2))
    assert r["camera"]["focal_refined_px"] == pytest.approx(true_f, rel=1e-6)  # the given camera ships
    return r


def test_a_depth_reversed_model_ships_as_its_twin(tmp_path):
    r = _build_given(tmp_path, CAR_0030)
    twins = r["camera"]["depth_reversal"]
    assert twins and twins[0]["twin_shipped"] is True and twins[0]["twin_error_ratio"] < 1.0, twins
    assert r["status"] == "ok", r["reason"]
    assert r["gt_error_deg"]["median"] <= 5.0 and len(r["frames"]) >= 40, (r["gt_error_deg"], len(r["frames"]))


def test_a_rejected_given_camera_ships_right_after_a_freed_mapping(tmp_path):
    r = _build_given(tmp_path, CAR_0005)
    last = r["camera"]["attempts"][-1]
    assert last["start"] == "given-focal-freed" and last.get("shipped") is True, r["camera"]["attempts"]
    true_f = 112 / np.tan(np.radians(CAR_0005["fov_deg"] / 2))
    assert abs(last["focal_px"] / true_f - 1) > 0.2  # the freed mapping settled on another focal
    assert r["status"] == "ok", r["reason"]
    assert r["gt_error_deg"]["median"] <= 3.0 and len(r["frames"]) >= 28, (r["gt_error_deg"], len(r["frames"]))
