"""Builders on real renders, real pycolmap reconstructions and real photographs."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from acciturn_data import so3  # noqa: E402
from builders.build import build  # noqa: E402
from builders.clips import Clip, iter_frames, read_clip_list  # noqa: E402
from builders.crops import drop_reason, make_crop  # noqa: E402
from builders.qa import check  # noqa: E402
from builders.segment import static_background  # noqa: E402
from builders.synthetic import SyntheticClipSpec, render_clip  # noqa: E402

from conftest import REALDATA  # noqa: E402
from helpers import file_hashes  # noqa: E402


def test_clip_list_csv_and_jsonl(tmp_path):
    (tmp_path / "a.csv").write_text("clip_id,path,category,fx,fy,cx,cy,stride\nc1,frames1,car,500,500,64,48,2\nc2,/abs/v.mp4,airplane,,,,,\n")
    clips = read_clip_list(tmp_path / "a.csv")
    assert clips[0].path == str(tmp_path / "frames1") and clips[0].stride == 2 and clips[0].K()[0, 0] == 500
    assert clips[1].category == "airplane" and clips[1].K() is None
    (tmp_path / "b.jsonl").write_text('{"clip_id": "x", "path": "p"}\n{"clip_id": "x", "path": "q"}\n')
    with pytest.raises(ValueError, match="duplicate clip_id"):
        read_clip_list(tmp_path / "b.jsonl")
    (tmp_path / "c.jsonl").write_text('{"clip_id": "bad.id", "path": "p"}\n')
    with pytest.raises(ValueError, match="invalid video id"):
        read_clip_list(tmp_path / "c.jsonl")


def test_video_frames_keep_their_source_numbers(tmp_path):
    import av

    path = tmp_path / "clip.mp4"
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for k in range(30):
            img = np.full((48, 64, 3), k * 8, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    got = [i for i, _, _ in iter_frames(Clip("v", str(path), stride=3, start=0.5, end=2.5))]
    assert got == [6, 9, 12, 15, 18, 21, 24]
    got = [i for i, _, _ in iter_frames(Clip("v", str(path), max_frames=4))]
    assert got == [0, 10, 19, 29]
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video")
    with pytest.raises(ValueError, match="cannot read video"):
        list(iter_frames(Clip("b", str(bad))))


def test_crop_intrinsics_follow_the_crop():
    K = np.array([[300.0, 0, 160], [0, 310.0, 120], [0, 0, 1]])
    mask = np.zeros((240, 320), bool)
    mask[60:140, 100:180] = True
    crop = make_crop(Image.new("RGB", (320, 240)), mask, K, size=128, margin=0.1)
    X = np.array([[0.1, -0.05, 2.0], [0.0, 0.0, 3.0], [-0.2, 0.1, 2.5]])
    for x in X:
        p = K @ x
        p = p[:2] / p[2]
        q = crop.K @ x
        q = q[:2] / q[2]
        x0, y0, x1, y1 = crop.bbox_xyxy
        np.testing.assert_allclose(q, (p - [x0, y0]) * 128 / (x1 - x0), atol=1e-9)
    assert crop.image.size == (128, 128) and np.asarray(crop.mask).max() == 255


def test_drop_reasons():
    m = np.zeros((100, 100), bool)
    assert drop_reason(None) == "lost" and drop_reason(m) == "lost"
    m[0:20, 40:60] = True
    assert drop_reason(m) == "cut by border"
    m[:] = False
    m[50:55, 50:55] = True
    assert drop_reason(m, min_side=24) == "too small"
    m[30:70, 30:70] = True
    assert drop_reason(m) is None


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("render")
    return render_clip(SyntheticClipSpec("r", mesh="box", texture="photo:chelsea", background="photo:rocket", frames=24,
                                         image_size=160, motion="roundabout", deg_per_frame=6.0, seed=1), root / "r")


def test_render_is_deterministic_and_ground_truth_is_a_turntable(rendered, tmp_path):
    again = render_clip(SyntheticClipSpec("r", mesh="box", texture="photo:chelsea", background="photo:rocket", frames=24,
                                          image_size=160, motion="roundabout", deg_per_frame=6.0, seed=1), tmp_path / "r")
    assert file_hashes(rendered) == file_hashes(again)
    R = np.asarray(json.loads((rendered / "meta.json").read_text())["R_gt"])
    steps = so3.angle_of(so3.relative(R[1:], R[:-1]))
    np.testing.assert_allclose(steps, 6.0, atol=1e-6)


@pytest.mark.parametrize("plate", [True, False])
def test_static_background_segmentation_matches_ground_truth(rendered, plate, tmp_path):
    if not plate:  # a temporal median needs an object that moves off each pixel: a car passing by
        rendered = render_clip(SyntheticClipSpec("p", mesh="box", texture="photo:chelsea", background="photo:rocket",
                                                 frames=24, image_size=160, motion="pass", distance=9.0, travel=4.5),
                               tmp_path / "p")
    frames = [Image.open(p).convert("RGB") for p in sorted((rendered / "frames").glob("*.jpg"))]
    gt = [np.asarray(Image.open(p)) > 127 for p in sorted((rendered / "masks").glob("*.png"))]
    bg = Image.open(rendered / "background.png").convert("RGB") if plate else None
    masks = static_background(frames, bg)
    ious = [(m & g).sum() / (m | g).sum() for m, g in zip(masks, gt)]
    assert min(ious) > (0.9 if plate else 0.75), ious


def test_qa_accepts_a_turntable_and_rejects_broken_geometry():
    n = 60
    R = so3.euler_to_matrix(np.arange(n) * 3.0, np.full(n, 20.0), np.zeros(n), degrees=True)
    assert check(n, n, 0.5, R)[0] is None
    bad = R.copy()
    bad[20:40] = so3.euler_to_matrix(np.arange(20, 40) * 3.0 + 180, np.full(20, 20.0), np.zeros(20), degrees=True)
    assert "rotation step of 177.0°" in check(n, n, 0.5, bad)[0]
    drift = R.copy()  # every other frame off by 5°: steps disagree with their neighbours
    drift[::2] = drift[::2] @ so3.rot_z(np.radians(5.0))
    assert "disagree" in check(n, n, 0.5, drift)[0]
    wobbly = so3.random_rotations(n, np.random.default_rng(0))
    assert check(n, n, 0.5, wobbly)[0] is not None
    assert "registered" in check(30, n, 0.5, R[:30])[0]
    assert "reprojection" in check(n, n, 3.5, R)[0]


def _recipe(tmp_path, clips, frames=24, size=160, **extra):
    recipe = {"name": "test-recipe", "version": "0.1.0", "license": "CC0-1.0",
              "config": {"crop_size": 160, "sfm": {"num_threads": 1}}, "synthetic": [], **extra}
    for k, (cid, mesh, tex, split) in enumerate(clips):
        recipe["synthetic"].append({"clip_id": cid, "mesh": mesh, "texture": tex, "background": "photo:coffee",
                                    "frames": frames, "deg_per_frame": 4.0, "image_size": size, "seed": k, "split": split})
    path = tmp_path / "recipe.json"
    path.write_text(json.dumps(recipe))
    return path


def test_bad_clips_are_recorded_and_the_build_goes_on(tmp_path, rendered):
    import acciturn_data

    (tmp_path / "broken.mp4").write_bytes(b"junk")
    (tmp_path / "few").mkdir()
    for k in range(3):
        Image.new("RGB", (64, 64)).save(tmp_path / "few" / f"{k}.png")
    K = json.loads((rendered / "meta.json").read_text())["K"]
    (tmp_path / "clips.csv").write_text(
        "clip_id,path,category,fx,fy,cx,cy,split\n"
        f"good,{rendered / 'frames'},car,{K[0][0]},{K[1][1]},{K[0][2]},{K[1][2]},train\n"
        f"broken,{tmp_path / 'broken.mp4'},car,,,,,train\n"
        f"few,{tmp_path / 'few'},car,,,,,train\n")
    rel = build(str(tmp_path / "clips.csv"), tmp_path / "out")
    videos = {v["video_id"]: v for v in acciturn_data.open_release(rel).videos.to_pylist()}
    assert videos["good"]["status"] == "ok" and videos["good"]["num_samples"] >= 20
    assert videos["broken"]["status"] == "failed" and "cannot read video" in videos["broken"]["failure_reason"]
    assert videos["few"]["status"] == "failed" and "too few frames" in videos["few"]["failure_reason"]
    report = json.loads((tmp_path / "out.work" / "report" / "build_report.json").read_text())
    assert report["counts"] == {"ok": 1, "rejected": 0, "failed": 2}
    assert (tmp_path / "out.work" / "report" / "poses.png").exists()
    s = acciturn_data.load("train", source=rel)[0]
    assert s["R_gt"] is not None and s["K"] is not None
    with pytest.raises(acciturn_data.ReleaseError, match="not calibrated"):
        acciturn_data.load("train", max_cali_err=7, source=rel)


def test_killed_build_resumes_to_the_same_release_and_ray_matches(tmp_path):
    recipe = _recipe(tmp_path, [("a_box", "box", "photo:chelsea", "train"), ("b_duck", "duck", "photo:astronaut", "train"),
                                ("c_globe", "globe", "photo:astronaut", "test")])
    ref = build(str(recipe), tmp_path / "ref")
    cmd = [sys.executable, "-m", "acciturn_data.cli", "build", str(recipe), "--out", str(tmp_path / "killed")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    work = tmp_path / "killed.work"
    deadline = time.time() + 300
    while time.time() < deadline and not (work / "a_box" / "result.json").exists():
        time.sleep(0.05)
    time.sleep(1.0)  # into the next clip
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(p.parent.name for p in work.glob("*/result.json"))
    assert 1 <= len(done) < 3, done
    resumed = build(str(recipe), tmp_path / "killed")
    assert file_hashes(ref) == file_hashes(resumed)
    ray = pytest.importorskip("ray")
    try:
        via_ray = build(str(recipe), tmp_path / "ray", executor="ray", workers=2)
    finally:
        ray.shutdown()
    assert file_hashes(ref) == file_hashes(via_ray)


@pytest.mark.slow  # 1.5 minutes; the same renders without intrinsics (test_unknown_intrinsics.py) stay in the default suite
def test_synthetic_textured_accuracy(tmp_path):
    """≥ 3 meshes, 100 frames, 3°/frame, photo backgrounds, static-background segmentation."""
    recipe = json.loads(_recipe(tmp_path, [("box", "box", "photo:chelsea", "train"), ("duck", "duck", "photo:astronaut", "train"),
                                           ("globe", "globe", "photo:astronaut", "train")], frames=100, size=256).read_text())
    for c in recipe["synthetic"]:
        c["deg_per_frame"] = 3.0
    recipe["config"] = {"crop_size": 256, "sfm": {"num_threads": 1}}
    path = tmp_path / "acc.json"
    path.write_text(json.dumps(recipe))
    build(str(path), tmp_path / "out", workers=2)
    for cid in ("box", "duck", "globe"):
        r = json.loads((tmp_path / "out.work" / cid / "result.json").read_text())
        assert r["status"] == "ok", (cid, r["reason"])
        g = r["gt_error_deg"]
        assert g["registered_share"] >= 0.95 and g["median"] <= 1.0 and g["p90"] <= 2.0, (cid, g)


def test_low_texture_is_accurate_or_rejected(tmp_path):
    path = _recipe(tmp_path, [("plain_box", "box", "plain:170,160,60", "train"), ("plain_duck", "duck", "plain:200,200,200", "train")],
                   frames=60, size=256)
    build(str(path), tmp_path / "out", workers=2)
    for cid in ("plain_box", "plain_duck"):
        r = json.loads((tmp_path / "out.work" / cid / "result.json").read_text())
        if r["status"] == "ok":
            assert r["gt_error_deg"]["median"] <= 3.0, (cid, r["gt_error_deg"])
        else:
            assert r["reason"]


@pytest.mark.slow  # 1.5-3 minutes; templeSparseRing without intrinsics stays in the default suite
@pytest.mark.skipif(not (REALDATA / "middlebury" / "templeRing").is_dir(), reason="../shared/realdata not present")
def test_temple_ring_real_photographs(tmp_path):
    from builders.intrinsics import source_camera
    from builders.middlebury import read_par
    from builders.sfm import SfmJob, SfmOptions, run_sfm_isolated

    root, names, Ks, Rs = read_par(REALDATA / "middlebury" / "templeRing")
    K = Ks[names[0]]  # one camera for the ring
    camera = source_camera(640, 480, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
    res = run_sfm_isolated(SfmJob(root, names, camera, tmp_path / "sfm", SfmOptions(num_threads=2)))
    assert res.ok and res.registered >= 45, (res.reason, res.registered)
    reg = [n for n in names if n in res.R]
    err = so3.pairwise_relative_errors_deg(res.rotations(reg), np.stack([Rs[n] for n in reg]))
    assert np.median(err) <= 0.5


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="known accuracy loss on this 12-frame 160 px clip since one self-calibrated "
                   "source-frame camera replaced per-crop cameras (82b1169): 1.85-2.0 deg against 0.93-0.98 before; "
                   "1.53 with sfm_mask_erode_px=0; SIFT on the same clip 1.25 (docs/benchmarks.md)")
def test_aliked_lightglue_path(tmp_path):
    path = _recipe(tmp_path, [("box", "box", "photo:chelsea", "train")], frames=12, size=160)
    recipe = json.loads(path.read_text())
    recipe["config"]["sfm"] = {"features": "aliked+lightglue", "num_threads": 2}
    path.write_text(json.dumps(recipe))
    build(str(path), tmp_path / "out")
    r = json.loads((tmp_path / "out.work" / "box" / "result.json").read_text())
    assert r["status"] == "ok" and r["gt_error_deg"]["median"] <= 1.0


def test_global_mapping_path_runs(tmp_path, rendered):
    import acciturn_data

    K = json.loads((rendered / "meta.json").read_text())["K"]
    (tmp_path / "clips.csv").write_text("clip_id,path,category,fx,fy,cx,cy\n"
                                        f"g,{rendered / 'frames'},car,{K[0][0]},{K[1][1]},{K[0][2]},{K[1][2]}\n")
    recipe = tmp_path / "r.json"
    recipe.write_text(json.dumps({"name": "global-test", "version": "0.1.0", "config": {"crop_size": 160,
                                  "sfm": {"mapper": "global", "num_threads": 2}}}))
    from builders.build import build as run_build

    rel = run_build(str(recipe), tmp_path / "out", work=tmp_path / "work", clips_file=str(tmp_path / "clips.csv"))
    r = json.loads((tmp_path / "work" / "g" / "result.json").read_text())
    assert r["sfm"]["registered"] >= 0.8 * r["sfm"]["num_images"], r.get("reason")
    assert acciturn_data.open_release(rel).videos.to_pylist()[0]["sfm_registered"] == r["sfm"]["registered"]


def test_turntable_angles_recover_turn_and_elevation():
    from builders.report import turntable_angles

    n = 40
    R = so3.euler_to_matrix(np.arange(n) * 3.0, np.full(n, 25.0), np.zeros(n), degrees=True)
    S = so3.random_rotations(1, np.random.default_rng(1))[0]
    az, el = turntable_angles(R @ S)  # any SfM world frame
    np.testing.assert_allclose(np.abs(np.diff(az)), 3.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(el), 25.0, atol=1e-6)
