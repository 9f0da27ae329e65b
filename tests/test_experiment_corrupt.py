"""Corruption of training clips' SfM rotations (builders.corrupt): each kind does what it says,
the choice of clips is seeded and limited to eligible clips, R_gt is untouched, and the
per-clip calibration error (the study's noise indicator) sees the corrupted clips."""

import numpy as np
import pytest

from acciturn_data import so3
from acciturn_data.writer import FrameSample, VideoEntry
from builders.corrupt import check_spec, corrupt_entries, corrupt_rotations, turn_axis


def _turn(n=40, deg_per_frame=8.0, elevation=20.0, start=30.0, S=None):
    """A clip turning about object z: R_i = Rx(e - 90°) Rz(-(start + i·step)) · S (camera-from-object)."""
    a = start + deg_per_frame * np.arange(n)
    R_true = so3.euler_to_matrix(a, np.full(n, elevation), np.zeros(n), degrees=True)
    S = np.eye(3) if S is None else S
    return R_true, R_true @ S


def _S(seed=3):
    return so3.random_rotations(1, np.random.default_rng(seed))[0]


def test_turn_axis_is_the_object_axis_in_the_sfm_frame():
    S = _S()
    _, R = _turn(S=S, deg_per_frame=9.0)  # 351° in all: past 180°
    u = turn_axis(R)
    expected = S.T @ np.array([0.0, 0.0, 1.0])
    assert min(np.linalg.norm(u - expected), np.linalg.norm(u + expected)) < 1e-6


def test_flip_turns_a_contiguous_run_by_180_degrees_about_the_turn_axis():
    _, R = _turn(S=_S())
    out, params = corrupt_rotations(R, "flip", np.random.default_rng(0))
    a, b = params["frames"]
    d = so3.geodesic_deg(out, R)
    assert 0.3 * len(R) - 1 <= b - a <= 0.6 * len(R) + 1 and (a == 0 or b == len(R))
    np.testing.assert_allclose(d[a:b], 180.0, atol=1e-6)
    np.testing.assert_allclose(np.delete(d, np.arange(a, b)), 0.0, atol=1e-6)
    # the flipped frames see the object from its other side: half a turn about the turn axis
    from scipy.spatial.transform import Rotation

    axes = Rotation.from_matrix(np.einsum("nji,njk->nik", R[a:b], out[a:b])).as_rotvec() / np.pi
    np.testing.assert_allclose(np.abs(axes @ turn_axis(R)), 1.0, atol=1e-6)


def test_scale_changes_the_size_of_the_turn_past_180_degrees():
    _, R = _turn(n=40, deg_per_frame=8.0, S=_S())  # 312° in all
    out, params = corrupt_rotations(R, "scale", np.random.default_rng(1))
    s = params["scale"]
    assert 0.4 <= s <= 0.7 or 1.5 <= s <= 2.2
    steps_in = so3.angle_of(np.einsum("nji,njk->nik", R[:-1], R[1:]))
    steps_out = so3.angle_of(np.einsum("nji,njk->nik", out[:-1], out[1:]))
    np.testing.assert_allclose(steps_out, s * steps_in, rtol=1e-6)
    np.testing.assert_allclose(out[0], R[0], atol=1e-12)


def test_noise_is_per_frame_and_sized():
    _, R = _turn(S=_S())
    out, params = corrupt_rotations(R, "noise", np.random.default_rng(2))
    d = so3.geodesic_deg(out, R)
    assert 15 <= params["sigma_deg"] <= 30
    assert 0.8 * params["sigma_deg"] < np.median(d) < 3 * params["sigma_deg"] and d.std() > 3


def _entries():
    entries = []
    for k in range(20):
        R_true, R = _turn(n=24, deg_per_frame=10.0, start=17.0 * k, elevation=5.0 + k, S=_S(k))
        frames = [FrameSample(frame_index=i, jpeg=b"", R_sfm=R[i], R_gt=R_true[i]) for i in range(len(R))]
        split = "val" if k >= 16 else "train"
        status = "rejected" if k == 3 else "ok"
        entries.append(VideoEntry(video_id=f"clip{k:02d}", split=split, category="car",
                                  frames=frames if status == "ok" else [], status=status))
    return entries


def test_corrupt_entries_is_seeded_and_only_touches_the_chosen_train_clips():
    entries = _entries()
    out, rec = corrupt_entries(entries, {"share": 0.4, "seed": 5})
    again, rec2 = corrupt_entries(entries, {"share": 0.4, "seed": 5})
    other, rec3 = corrupt_entries(entries, {"share": 0.4, "seed": 6})
    assert rec == rec2 and rec["clips"] != rec3["clips"]
    assert rec["eligible"] == [f"clip{k:02d}" for k in range(16) if k != 3]
    assert len(rec["clips"]) == round(0.4 * 15) == 6
    assert set(rec["clips"]) <= set(rec["eligible"])
    assert {c["kind"] for c in rec["clips"].values()} <= {"flip", "scale", "noise"}
    for e, o, a in zip(entries, out, again):
        R_in = np.stack([f.R_sfm for f in e.frames]) if e.frames else np.zeros((0, 3, 3))
        R_out = np.stack([f.R_sfm for f in o.frames]) if o.frames else np.zeros((0, 3, 3))
        np.testing.assert_array_equal(R_out, np.stack([f.R_sfm for f in a.frames]) if a.frames else R_out)
        assert all(np.array_equal(f.R_gt, g.R_gt) for f, g in zip(e.frames, o.frames))
        if e.video_id in rec["clips"]:
            assert so3.geodesic_deg(R_out, R_in).max() > 10
        else:
            np.testing.assert_array_equal(R_out, R_in)
    assert corrupt_entries(entries, None) == (entries, None)
    assert corrupt_entries(entries, {"share": 0.0})[1]["clips"] == {}


def test_calibration_error_flags_the_corrupted_clips():
    """With a perfect stage-1 model (R_pred = R_gt) clean clips calibrate to ~0°, every kind of
    corruption to far above the paper's 7° filter."""
    out, rec = corrupt_entries(_entries(), {"share": 0.6, "seed": 1})
    kinds = set()
    for e in out:
        if e.status != "ok":
            continue
        R_sfm, R_gt = np.stack([f.R_sfm for f in e.frames]), np.stack([f.R_gt for f in e.frames])
        _, err = so3.calibrate(R_sfm, R_gt)
        if e.video_id in rec["clips"]:
            kinds.add(rec["clips"][e.video_id]["kind"])
            assert err > 10, (e.video_id, rec["clips"][e.video_id], err)
        else:
            assert err < 1e-6
    assert kinds == {"flip", "scale", "noise"}


@pytest.mark.parametrize("spec, message", [
    ([0.3], "expected an object of CorruptSpec settings"),
    ({"share": 1.5}, "share must be a number in"),
    ({"share": 0.2, "kinds": ["swap"]}, r"kinds\[0\]: expected one of 'flip', 'scale', 'noise'"),
    ({"seed": -1}, "seed must be a non-negative integer"),
    ({"shares": 0.2}, "shares: unknown key; did you mean 'share'"),
    ({"kinds": []}, "kinds must be a non-empty list"),
])
def test_bad_settings_name_the_recipe_and_the_problem(spec, message):
    with pytest.raises(ValueError, match=message) as info:
        check_spec(spec, "my.json")
    assert str(info.value).startswith("my.json:")


def test_a_bad_corrupt_setting_fails_the_build_before_any_work(tmp_path):
    import json

    from builders.build import build

    recipe = {"name": "r", "version": "0.1.0", "config": {}, "corrupt": {"share": 2},
              "synthetic": [{"clip_id": "a", "mesh": "box", "frames": 8}]}
    path = tmp_path / "r.json"
    path.write_text(json.dumps(recipe))
    with pytest.raises(ValueError, match=r"r\.json: corrupt: share must be a number in \[0, 1\]"):
        build(str(path), tmp_path / "out", work=tmp_path / "work")
    assert not (tmp_path / "work").exists() and not (tmp_path / "out").exists()
