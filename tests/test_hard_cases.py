"""Clips that look like the failures on real photo turntables (builders.hard_cases), through
``acciturn build`` without intrinsics and with ``segmenter: none``: low-texture near-symmetric
objects, small frames, views cropped and resized one by one, a clip half blurred and a car that
stops for a while.

Nothing ships with a median pairwise error above 5°, every rejection names its statistic in the
video row, and the partial clip ships its right frames."""

import json

import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from builders.build import build  # noqa: E402
from builders.hard_cases import default_cases, write_hard_cases  # noqa: E402


@pytest.fixture(scope="module")
def hard_build(tmp_path_factory):
    root = tmp_path_factory.mktemp("hard")
    clips = write_hard_cases(root / "src", default_cases(frames=40, deg_per_frame=9.0))
    recipe = root / "recipe.json"
    recipe.write_text(json.dumps({"name": "hard", "version": "0.1.0",
                                  "config": {"segmenter": "none", "sfm": {"num_threads": 1}}}))
    rel = build(str(recipe), root / "out", clips_file=str(clips), workers=2)
    results = {p.parent.name: json.loads(p.read_text()) for p in (root / "out.work").glob("*/result.json")}
    return rel, results


def test_no_wrong_clip_ships(hard_build):
    _, results = hard_build
    assert len(results) == len(default_cases())
    shipped = {cid: r["gt_error_deg"]["median"] for cid, r in results.items() if r["status"] == "ok"}
    assert all(err <= 5.0 for err in shipped.values()), shipped
    assert {"small_car", "blurred_car", "stopping_car"} <= set(shipped), {c: r["reason"] for c, r in results.items()}


def test_a_car_that_stops_ships_every_frame(hard_build):
    # 10 of its 50 frames hold one view: still steps, not a rate jump that cuts the clip
    _, results = hard_build
    r = results["stopping_car"]
    assert r["status"] == "ok" and r["frames_inconsistent"] == 0 and r["frames_unregistered"] == 0, r["dropped"]
    assert r["qa"]["break_steps"] == 0 and 9 <= r["qa"]["still_steps"] <= 11, r["qa"]


def test_every_rejection_names_its_statistic_in_the_video_row(hard_build):
    import acciturn_data

    rel, results = hard_build
    rows = {v["video_id"]: v for v in acciturn_data.open_release(rel).videos.to_pylist()}
    rejected = [cid for cid, r in results.items() if r["status"] == "rejected"]
    assert rejected
    for cid in rejected:
        row = rows[cid]
        assert row["qa_failed_check"] and row["failure_reason"].startswith("QA: "), row
        column = f"qa_{row['qa_failed_check']}"
        if column in row:
            assert row[column] is not None, (cid, column)


def test_the_partial_clip_ships_its_right_frames_and_counts_the_rest(hard_build):
    import acciturn_data

    rel, results = hard_build
    r = results["blurred_car"]
    sharp = round(0.55 * 40)
    assert r["status"] == "ok" and r["gt_error_deg"]["median"] <= 5.0, r["gt_error_deg"]
    assert len(r["frames"]) >= 0.9 * sharp and r["frames_unregistered"] == 40 - len(r["frames"])
    assert r["dropped"]["not registered by SfM"] == r["frames_unregistered"]
    row = next(v for v in acciturn_data.open_release(rel).videos.to_pylist() if v["video_id"] == "blurred_car")
    assert row["num_samples"] == len(r["frames"]) and row["frames_unregistered"] == r["frames_unregistered"]
    assert row["qa_turn_span_deg"] >= 90.0
