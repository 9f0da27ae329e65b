"""SfM without intrinsics (as for every web video): one self-calibrated camera per clip, focal
priors, and QA that rejects a camera the images do not support. Accuracy is measured against
ground truth: renders with known poses and Middlebury's templeRing / templeSparseRing."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from acciturn_data import so3  # noqa: E402
from builders.build import build  # noqa: E402
from builders.intrinsics import (DEFAULT_FOV_DEG, focal_35mm_from_metadata, focal_from_fov,  # noqa: E402
                                 fov_from_focal, source_camera, video_focal_35mm)
from builders.qa import CameraChecks, CameraFit, QAOptions, camera_reason, check  # noqa: E402
from builders.synthetic import SyntheticClipSpec, render_clip  # noqa: E402

from conftest import REALDATA  # noqa: E402


# --------------------------------------------------------------------------- priors


def test_focal_prior_order():
    given = source_camera(640, 480, fx=500, fy=510, cx=320, cy=240, fov_deg=30, recipe_fov_deg=40, focal_35mm=26)
    assert given.given and given.focal_source == "clip-list" and given.K()[1, 1] == 510
    clip_fov = source_camera(640, 480, fov_deg=30, recipe_fov_deg=40, focal_35mm=26)
    assert not clip_fov.given and clip_fov.focal_source == "clip-list-fov"
    assert clip_fov.focal_prior_px == pytest.approx(focal_from_fov(640, 30))
    recipe = source_camera(640, 480, recipe_fov_deg=40, focal_35mm=26)
    assert recipe.focal_source == "recipe-fov" and fov_from_focal(640, recipe.focal_prior_px) == pytest.approx(40)
    meta = source_camera(640, 480, focal_35mm=26)
    assert meta.focal_source == "video-metadata" and meta.focal_prior_px == pytest.approx(640 * 26 / 36)
    default = source_camera(640, 480)
    assert default.focal_source == "default-fov" and fov_from_focal(640, default.focal_prior_px) == pytest.approx(DEFAULT_FOV_DEG)
    assert default.principal_point == (320.0, 240.0)
    partial = source_camera(640, 480, fx=500)  # a focal without cx, cy: a prior, not a fixed camera
    assert not partial.given and partial.focal_source == "clip-list-fov" and partial.focal_prior_px == 500
    scaled = source_camera(640, 480, fx=500, fy=500, cx=300, cy=250).scaled(0.5)
    assert (scaled.width, scaled.height, scaled.fx, scaled.principal_point) == (320, 240, 250, (150, 125))


def test_focal_from_video_metadata(tmp_path):
    av = pytest.importorskip("av")
    path = tmp_path / "phone.mkv"
    with av.open(str(path), "w") as c:
        c.metadata["com.apple.quicktime.camera.focal_length.35mm_equivalent"] = "26"
        s = c.add_stream("mpeg4", rate=10)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for _ in range(3):
            for p in s.encode(av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    assert video_focal_35mm(str(path)) == 26.0
    from PIL import Image

    from builders.intrinsics import image_focal_35mm

    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 28  # FocalLengthIn35mmFilm
    Image.new("RGB", (64, 48)).save(tmp_path / "photo.jpg", exif=exif)
    assert image_focal_35mm(str(tmp_path / "photo.jpg")) == 28.0
    Image.new("RGB", (64, 48)).save(tmp_path / "plain.jpg")
    assert image_focal_35mm(str(tmp_path / "plain.jpg")) is None
    assert focal_35mm_from_metadata({"encoder": "Lavf", "comment": "35"}) is None
    assert video_focal_35mm(str(tmp_path / "missing.mp4")) is None


# --------------------------------------------------------------------------- QA on the camera


def _camera(given=False, **checks):
    return CameraFit(given, 300.0, CameraChecks(**{"fov_deg": 45.0, "focal_at_bound": False, **checks}))


CAMERA_CASES = [  # (given, checks, expected substring of the reason or None, what the case is)
    (False, dict(focal_perturb_turn_change=0.001, turn_per_frame_deg=3.0), None, "a determined focal"),
    (False, dict(focal_at_bound=True), "pinned at a bound", "a focal at COLMAP's bound"),
    (False, dict(fov_deg=152.0), "implausible field of view", "too wide"),
    (False, dict(fov_deg=3.0), "implausible field of view", "too narrow"),
    (False, dict(focal_perturb_turn_change=0.2, turn_per_frame_deg=3.0), "do not determine the focal", "turn follows the focal"),
    (False, dict(focal_perturb_turn_change=0.0, focal_perturb_focal_change=0.15, turn_per_frame_deg=3.0), "ends 15% away",
     "the focal does not come back"),
    (False, dict(focal_perturb_turn_change=0.5, turn_per_frame_deg=0.1), None,
     "a clip that hardly turns: the relative change of a tiny turn is noise, not evidence"),
    (True, dict(given_focal_free_ratio=1.6, given_focal_free_error_gain=0.1, given_focal_free_turn_change=0.2),
     "given intrinsics disagree", "a given focal the images move"),
    (True, dict(given_focal_free_ratio=1.4, given_focal_free_error_gain=0.002, given_focal_free_turn_change=0.026), None,
     "a free focal that moves but explains the images hardly better"),
    (True, dict(given_focal_free_ratio=2.9, given_focal_free_error_gain=0.03, given_focal_free_turn_change=0.01), None,
     "a large move on a flat cost with the same turn"),
    (True, dict(given_focal_free_ratio=1.7, given_focal_free_error_gain=0.06, given_focal_free_turn_change=0.01), "disagree",
     "a move that explains the images clearly better"),
    (True, dict(given_focal_free_ratio=1.1, given_focal_free_error_gain=-2000.0), "could not be checked",
     "bundle adjustment diverged"),
    (True, dict(given_focal_free_ratio=1.52, given_focal_free_error_gain=0.005, given_focal_free_turn_change=0.08), None,
     "a sphere: the free focal drifts on a flat cost and the turn follows it"),
    (True, dict(given_focal_free_ratio=1.97, given_focal_free_error_gain=0.028, given_focal_free_turn_change=0.054), "disagree",
     "weak evidence in the error, but the rotations move with the focal"),
    (True, dict(given_focal_free_ratio=1.1), None, "a given focal within 25%"),
    (True, dict(given_focal_free_ratio=5.3, given_focal_free_error_gain=0.036, given_focal_free_turn_change=0.034),
     "fits another camera", "a depth-reversed model: the free focal runs 5x long on a flat cost"),
    (True, dict(given_focal_free_ratio=0.2, given_focal_free_error_gain=0.001, given_focal_free_turn_change=0.0),
     "fits another camera", "a free focal 5x short, whatever the error"),
    (True, dict(fov_deg=150.0), None, "a given camera is not second-guessed by its field of view"),
]


@pytest.mark.parametrize("given,checks,expected,case", CAMERA_CASES, ids=[c[3] for c in CAMERA_CASES])
def test_camera_qa_reasons(given, checks, expected, case):
    reason = camera_reason(_camera(given=given, **checks))
    if expected is None:
        assert reason is None, (case, reason)
    else:
        assert reason is not None and expected in reason, (case, reason)


def test_step_halves_that_disagree_are_rejected():
    n = 40
    steps = np.where(np.arange(n) < n // 2, 1.5, 6.0)  # the turn per frame jumps from 1.5 to 6 degrees
    R = so3.euler_to_matrix(np.cumsum(steps), np.full(n, 20.0), np.zeros(n), degrees=True)
    reason, stats = check(n, n, 0.5, R, QAOptions(step_abs_tol_deg=10, max_jump_ratio=100))
    assert stats["step_half_ratio"] == pytest.approx(4.0, rel=1e-6) and "halves" in reason
    smooth = so3.euler_to_matrix(np.arange(n) * 3.0, np.full(n, 20.0), np.zeros(n), degrees=True)
    assert check(n, n, 0.5, smooth, camera=_camera(focal_perturb_turn_change=0.0))[0] is None


# --------------------------------------------------------------------------- renders, K withheld

RENDERS = {  # clip id: (mesh, texture, horizontal FOV)
    "box": ("box", "photo:chelsea", 40.0),
    "duck": ("duck", "photo:astronaut", 40.0),
    "car": ("car:7", "photo:astronaut", 40.0),
    "duck_tele": ("duck", "photo:astronaut", 18.0),  # long lens
}


@pytest.fixture(scope="module")
def withheld_build(tmp_path_factory):
    """One build of the renders from a clip list without intrinsics, plus two clips whose
    given K is half the true one."""
    root = tmp_path_factory.mktemp("withheld")
    rows, truth = [], {}
    for cid, (mesh, texture, fov) in RENDERS.items():
        distance = 3.2 * math.tan(math.radians(20.0)) / math.tan(math.radians(fov / 2))  # same object size
        spec = SyntheticClipSpec(cid, mesh=mesh, texture=texture, frames=100, image_size=256, deg_per_frame=3.0,
                                 fov_deg=fov, distance=distance, seed=1)
        src = render_clip(spec, root / "src" / cid)
        K = json.loads((src / "meta.json").read_text())["K"]
        truth[cid] = K[0][0]
        rows.append({"clip_id": cid, "path": str(src / "frames")})  # no fx, fy, cx, cy: as for a web video
        if cid in ("box", "duck_tele"):
            rows.append({"clip_id": f"{cid}_half_k", "path": str(src / "frames"), "fx": K[0][0] / 2, "fy": K[1][1] / 2,
                         "cx": K[0][2], "cy": K[1][2]})
    clips = root / "clips.csv"
    with clips.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["clip_id", "path", "fx", "fy", "cx", "cy"])
        w.writeheader()
        w.writerows(rows)
    recipe = root / "recipe.json"
    recipe.write_text(json.dumps({"name": "withheld", "version": "0.1.0",
                                  "config": {"crop_size": 256, "sfm": {"num_threads": 1}}}))
    rel = build(str(recipe), root / "out", clips_file=str(clips), workers=2)
    results = {cid: json.loads((root / "out.work" / cid / "result.json").read_text())
               for cid in [r["clip_id"] for r in rows]}
    return rel, results, truth


@pytest.mark.parametrize("cid", list(RENDERS))
def test_renders_without_intrinsics_are_accurate(withheld_build, cid):
    _, results, truth = withheld_build
    r = results[cid]
    assert r["status"] == "ok", r["reason"]
    g, cam = r["gt_error_deg"], r["camera"]
    assert g["registered_share"] >= 0.95 and g["median"] <= 1.5 and g["p90"] <= 3.0, (cid, g)
    assert not cam["given"] and cam["focal_source"] == "default-fov"
    assert abs(cam["focal_refined_px"] / truth[cid] - 1) <= 0.05, (cid, cam["focal_refined_px"], truth[cid])
    assert r["qa"]["mean_reproj_error_px"] <= 2.0  # in work-frame (about crop) pixels
    if cid == "duck_tele":  # the 60 degree prior is 3.6x too short, yet the camera checks pass: no restart paid
        assert [a["start"] for a in cam["attempts"]] == ["default-fov"], cam["attempts"]


@pytest.mark.parametrize("cid", ["box_half_k", "duck_tele_half_k"])
def test_a_wrong_given_focal_is_rejected_or_correct(withheld_build, cid):
    _, results, _ = withheld_build
    r = results[cid]
    if r["status"] == "ok":
        assert r["gt_error_deg"]["median"] <= 5.0, r["gt_error_deg"]
    else:
        assert r["status"] == "rejected" and "given intrinsics" in r["reason"], r["reason"]


def test_no_wrong_clip_is_released_and_rows_record_the_camera(withheld_build):
    import acciturn_data

    rel, results, truth = withheld_build
    for cid, r in results.items():  # must hold: nothing with a median error above 5 degrees ships as ok
        if r["status"] == "ok":
            assert r["gt_error_deg"]["median"] <= 5.0, (cid, r["gt_error_deg"])
    release = acciturn_data.open_release(rel)
    rows = {v["video_id"]: v for v in release.videos.to_pylist()}
    box = rows["box"]
    assert box["intrinsics_estimated"] and box["focal_source"] == "default-fov"
    assert box["focal_prior_px"] == pytest.approx(focal_from_fov(256, DEFAULT_FOV_DEG))
    assert box["focal_ratio"] == pytest.approx(box["focal_refined_px"] / box["focal_prior_px"])
    assert box["qa_fov_deg"] == pytest.approx(fov_from_focal(256, box["focal_refined_px"]))
    assert box["qa_focal_perturb_turn_change"] is not None and box["qa_step_half_ratio"] >= 1.0
    half = rows["box_half_k"]
    assert not half["intrinsics_estimated"] and half["focal_source"] == "clip-list"
    assert half["qa_given_focal_free_ratio"] is not None and half["qa_given_focal_free_ratio"] > 1.25
    # a crop's K is its crop transform applied to the refined source camera
    ds = acciturn_data.load(split="train", video_ids=["box"], source=rel)
    s = ds[0]
    f = box["focal_refined_px"]
    x0, y0, x1, _ = s["bbox_xyxy"]
    scale = 256 / (x1 - x0)
    np.testing.assert_allclose(s["K"], [[scale * f, 0, scale * (128 - x0)], [0, scale * f, scale * (128 - y0)], [0, 0, 1]],
                               rtol=1e-9, atol=1e-6)


# --------------------------------------------------------------------------- real photographs


def _middlebury(name):
    from builders.middlebury import read_par

    root, names, Ks, Rs = read_par(REALDATA / "middlebury" / name)
    return root, names, Ks[names[0]], Rs


@pytest.mark.skipif(not (REALDATA / "middlebury").is_dir(), reason="../shared/realdata not present")
@pytest.mark.parametrize("name,min_registered,max_median", [
    pytest.param("templeRing", 45, 1.0, marks=pytest.mark.slow),  # about 4 minutes: exhaustive pairs and restarts
    ("templeSparseRing", 15, 2.0)])
def test_middlebury_rings_without_intrinsics(tmp_path, name, min_registered, max_median):
    from builders.sfm import SfmJob, SfmOptions, run_sfm_isolated

    root, names, K, Rs = _middlebury(name)
    # accuracy, not cost: templeRing takes 200-210 s of the default 240 s budget on one idle core
    # here, and a busy host must not turn it into "gave up: budget" (cost: benchmarks/bench_sfm.py)
    opts = SfmOptions(num_threads=1, time_budget_s=900)
    res = run_sfm_isolated(SfmJob(root, names, source_camera(640, 480), tmp_path / "sfm", opts))
    assert res.ok and res.registered >= min_registered, (res.reason, res.registered)
    reg = [n for n in names if n in res.R]
    err = so3.pairwise_relative_errors_deg(res.rotations(reg), np.stack([Rs[n] for n in reg]))
    assert np.median(err) <= max_median, np.median(err)
    assert abs(res.camera["focal_refined_px"] / K[0, 0] - 1) <= 0.02, res.camera["focal_refined_px"]
    assert camera_reason(CameraFit.from_record(res.camera)) is None

    half = source_camera(640, 480, fx=K[0, 0] / 2, fy=K[1, 1] / 2, cx=K[0, 2], cy=K[1, 2])
    wrong = run_sfm_isolated(SfmJob(root, names, half, tmp_path / "sfm-half", opts))
    reg = [n for n in names if n in wrong.R]
    err = so3.pairwise_relative_errors_deg(wrong.rotations(reg), np.stack([Rs[n] for n in reg]))
    if np.median(err) > 5.0:
        assert "given intrinsics" in (camera_reason(CameraFit.from_record(wrong.camera)) or ""), wrong.camera["checks"]
