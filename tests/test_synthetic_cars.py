"""Procedural cars and aeroplanes: determinism, the documented object frame (checked on real
TinyRenderer renders), the synthetic-cars recipe, and static-background masks and crops on it."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("pybullet")
pytest.importorskip("skimage")

from acciturn_data import so3  # noqa: E402
from builders import procedural  # noqa: E402
from builders.crops import drop_reason, make_crop  # noqa: E402
from builders.segment import static_background  # noqa: E402
from builders.synthetic import SyntheticClipSpec, fit_distance, intrinsics, render_clip, render_views  # noqa: E402
from builders.synthetic_cars import (HELDOUT_TEST_BASE, TRAIN_SEED_LIMIT, clip_specs, expand_recipe,  # noqa: E402
                                     recipe)
from helpers import file_hashes  # noqa: E402

RECIPES = Path(__file__).resolve().parents[1] / "builders" / "recipes"


def test_instances_are_deterministic_and_vary():
    a, b = procedural.car(11), procedural.car(11)
    assert [(p.name, p.size, p.position, p.rpy, p.rgb) for p in a.parts] == [(p.name, p.size, p.position, p.rpy, p.rgb) for p in b.parts]
    assert all(np.array_equal(a.textures[k], b.textures[k]) for k in a.textures)
    geometry = procedural.car(11, with_textures=False)
    assert [p.position for p in geometry.parts] == [p.position for p in a.parts] and not geometry.textures
    sizes = {procedural.car(s).half_extents for s in range(6)}
    assert len(sizes) == 6
    assert len({procedural.car(s).style for s in range(40)}) == 4
    plane = procedural.make("airplane", 3)
    assert plane.category == "airplane" and plane.part("fin").position[0] < 0 < plane.part("nose").position[0]
    with pytest.raises(ValueError, match="unknown procedural category"):
        procedural.make("boat", 1)
    with pytest.raises(ValueError, match="non-negative integer"):
        procedural.parse("car:x")


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_car_object_frame_is_x_forward_z_up_centred(seed):
    inst = procedural.car(seed)
    pts = procedural.corners(inst)
    np.testing.assert_allclose((pts.min(0) + pts.max(0)) / 2, 0, atol=1e-9)  # origin: bounding-box centre
    np.testing.assert_allclose((pts.max(0) - pts.min(0)) / 2, inst.half_extents, atol=1e-9)
    x = {p.name: p.position[0] for p in inst.parts}
    z = {p.name: p.position[2] for p in inst.parts}
    assert x["headlight_left"] > 0.6 and x["grille"] > 0.6 and x["taillight_left"] < -0.6
    assert x["windscreen"] > x["roof"] > x["rear_window"]
    assert z["roof"] > z["body"] > z["wheel_front_left"]
    assert inst.part("wheel_front_left").position[1] > 0 > inst.part("wheel_front_right").position[1]  # y left


def _project(R, t, K, X):
    x = K @ (R @ X + t)
    return x[:2] / x[2]


def test_renders_follow_the_documented_frame():
    """Front view (azimuth 90°) shows the headlights where the frame puts them, the rear view
    (-90°) the red tail lights, and the roof projects above the wheels."""
    inst = procedural.car(5)
    size, fov = 192, 40.0
    K = intrinsics(size, fov)
    R = so3.euler_to_matrix(np.array([90.0, -90.0]), np.array([15.0, 15.0]), np.zeros(2), degrees=True)
    t = np.array([0.0, 0.0, 4.0])
    (front, fmask), (rear, rmask) = render_views("car:5", "instance", R, np.full(2, 4.0), size, fov, np.tile([0, -1, -1.0], (2, 1)))

    def colour(img, mask, R_, name, out):
        p = inst.part(name)
        uv = _project(R_, t, K, np.asarray(p.position) + [out, 0, 0])
        u, v = int(uv[0]), int(uv[1])
        assert mask[v, u], name
        return img[v - 1:v + 2, u - 1:u + 2].reshape(-1, 3).mean(0)

    for side in ("left", "right"):
        r, g, b = colour(front, fmask, R[0], f"headlight_{side}", 0.02)
        assert min(r, g) > 150 and r < 2 * g, (side, r, g, b)  # bright, not red
        r, g, b = colour(rear, rmask, R[1], f"taillight_{side}", -0.02)
        assert r > 1.8 * g and r > 1.8 * b, (side, r, g, b)  # red
    roof = _project(R[0], t, K, np.asarray(inst.part("roof").position))
    wheel = _project(R[0], t, K, np.asarray(inst.part("wheel_front_left").position))
    assert roof[1] < wheel[1] - 10  # z up is up in the image


def test_turntable_ground_truth_matches_the_frame_and_is_deterministic(tmp_path):
    spec = SyntheticClipSpec("t", mesh="car:8", texture="instance", background="photo:chelsea:4", frames=6,
                             deg_per_frame=60.0, start_azimuth=10.0, elevation=20.0, image_size=128, noise=3.0, seed=2)
    assert spec.category == "car"
    out = render_clip(spec, tmp_path / "a")
    assert file_hashes(out) == file_hashes(render_clip(spec, tmp_path / "b"))
    meta = json.loads((out / "meta.json").read_text())
    R, t, K = np.asarray(meta["R_gt"]), np.asarray(meta["t_gt"]), np.asarray(meta["K"])
    a, e, th = so3.matrix_to_euler(R, degrees=True)
    yaw = 10.0 + 60.0 * np.arange(6)
    np.testing.assert_allclose(np.cos(np.radians(a - (-90 - yaw))), 1.0, atol=1e-9)  # azimuth = -90° - yaw
    np.testing.assert_allclose(e, 20.0, atol=1e-9)
    np.testing.assert_allclose(th, 0.0, atol=1e-9)
    inst = procedural.car(8)
    for i in range(6):  # the object's centre projects inside its ground-truth mask
        mask = np.asarray(Image.open(out / "masks" / f"{i:06d}.png")) > 127
        u, v = _project(R[i], t[i], K, np.zeros(3))
        assert mask[int(v), int(u)]
    textured = [p.texture for p in inst.parts if p.texture]
    assert len(set(textured)) == len(textured) >= 14  # every panel, window and tyre its own texture
    assert not np.array_equal(inst.textures["paint_left"], inst.textures["paint_right"])


def test_spec_checks_mesh_category_and_texture():
    with pytest.raises(ValueError, match="contradicts"):
        SyntheticClipSpec("c", mesh="airplane:1", category="car")
    assert SyntheticClipSpec("c", mesh="airplane:1").category == "airplane"
    assert SyntheticClipSpec("c", mesh="duck").category == "car"
    with pytest.raises(ValueError, match="needs a procedural mesh"):
        SyntheticClipSpec("c", mesh="duck", texture="instance")
    with pytest.raises(ValueError, match="mesh 'tank:1'"):
        SyntheticClipSpec("c", mesh="tank:1")
    with pytest.raises(ValueError, match="background"):
        render_clip(SyntheticClipSpec("c", mesh="car:1", background="video:x", frames=1, image_size=32), "/nonexistent/never")


def test_recipe_defaults_and_shipped_file():
    r = recipe()
    clips = r["synthetic"]
    assert r["name"] == "synthetic-cars" and len(clips) >= 150
    assert len({c["clip_id"] for c in clips}) == len(clips)
    seeds = [procedural.parse(c["mesh"])[1] for c in clips]
    assert len(set(seeds)) == len(seeds) and max(seeds) < TRAIN_SEED_LIMIT <= HELDOUT_TEST_BASE
    assert {c["motion"] for c in clips} == {"donut", "roundabout", "pass"}
    assert all(0 <= c["elevation"] <= 35 for c in clips)
    turns = [abs(c["deg_per_frame"]) * (c["frames"] - 1) for c in clips if c["motion"] != "pass"]
    assert min(turns) >= 199.9 and max(turns) <= 400.1
    assert {np.sign(c["deg_per_frame"]) for c in clips if c["motion"] != "pass"} == {-1.0, 1.0}
    az = [c["start_azimuth"] for c in clips if c["motion"] != "pass"]
    assert min(az) < -120 and max(az) > 120
    assert len({c["background"].split(":")[1] for c in clips}) >= 5 and all(c["background"].startswith("photo:") for c in clips)
    assert any(c["blur"] > 0 for c in clips) and any(c["noise"] > 0 for c in clips) and len({c["jpeg_quality"] for c in clips}) > 5
    assert sum(c["split"] == "val" for c in clips) == 15 and {c["split"] for c in clips} == {"train", "val"}
    shipped = expand_recipe(json.loads((RECIPES / "synthetic-cars.json").read_text()))
    assert shipped["synthetic"] == clips and shipped["config"]["segmenter"] == "static-background"
    for c in clips[:3]:
        SyntheticClipSpec(**{k: v for k, v in c.items() if k != "split"})  # the builder's own construction


def test_recipe_is_deterministic_and_sized_by_its_parameters():
    a, b = recipe(8, frames=20, seed=4), recipe(8, frames=20, seed=4)
    assert a == b
    assert all(c["frames"] == 20 for c in a["synthetic"]) and len(a["synthetic"]) == 8
    other = recipe(8, frames=20, seed=5)
    assert {c["mesh"] for c in other["synthetic"]}.isdisjoint({c["mesh"] for c in a["synthetic"]})
    planes = recipe(3, frames=10, category="airplane")
    assert planes["name"] == "synthetic-airplanes" and {c["category"] for c in planes["synthetic"]} == {"airplane"}
    with pytest.raises(ValueError, match=r"synthetic-cars\.json: generator\.instances: unknown key; did you mean 'n_instances'"):
        expand_recipe({"generator": {"name": "synthetic-cars", "instances": 3}}, "synthetic-cars.json")
    with pytest.raises(ValueError, match="name out of synthetic-cars"):
        expand_recipe({"generator": {"name": "synthetic-boats"}})
    with pytest.raises(ValueError, match="frames must be at least 8"):
        expand_recipe({"generator": {"name": "synthetic-cars", "n_instances": 2, "frames": 3}})
    assert expand_recipe({"name": "x", "synthetic": []}) == {"name": "x", "synthetic": []}


def test_fitted_distance_keeps_every_frame_inside(tmp_path):
    for spec in clip_specs(4, frames=16, image_size=96, seed=9) + [
            SyntheticClipSpec("p", mesh="airplane:2", texture="instance", motion="roundabout", frames=16, deg_per_frame=20,
                              image_size=96, heading=90.0)]:
        spec = replace(spec, distance=fit_distance(spec)) if spec.clip_id == "p" else spec
        out = render_clip(spec, tmp_path / spec.clip_id)
        masks = [np.asarray(Image.open(p)) > 127 for p in sorted((out / "masks").glob("*.png"))]
        assert all(drop_reason(m, min_side=16) is None for m in masks), spec.clip_id
    tight = SyntheticClipSpec("d", mesh="car:1", frames=8, deg_per_frame=45, image_size=96)
    d = fit_distance(tight)
    out = render_clip(replace(tight, distance=d * 0.7), tmp_path / "close")
    masks = [np.asarray(Image.open(p)) > 127 for p in sorted((out / "masks").glob("*.png"))]
    assert any(drop_reason(m) == "cut by border" for m in masks)  # closer than the fit: frames get cut


def test_static_background_masks_and_crops_on_recipe_clips(tmp_path):
    """Rendered recipe clips (photo backgrounds, noise, blur, JPEG): the builder's
    static-background segmentation against the renderer's masks, then the crops. A car whose
    paint matches the photo behind it loses part of its mask (as with real footage), so the
    bounds are on the distribution over frames."""
    ious, boxes, inside, fill = [], [], [], []
    for spec in clip_specs(6, frames=8, image_size=160, seed=1):
        out = render_clip(spec, tmp_path / spec.clip_id)
        frames = [Image.open(p).convert("RGB") for p in sorted((out / "frames").glob("*.jpg"))]
        gt = [np.asarray(Image.open(p)) > 127 for p in sorted((out / "masks").glob("*.png"))]
        masks = static_background(frames, Image.open(out / "background.png").convert("RGB"))
        K = np.asarray(json.loads((out / "meta.json").read_text())["K"])
        for frame, m, g in zip(frames, masks, gt):
            assert m is not None and drop_reason(m) is None, spec.clip_id
            ious.append((m & g).sum() / (m | g).sum())
            crop, ref = make_crop(frame, m, K, size=96), make_crop(frame, g, K, size=96)
            fill.append((np.asarray(crop.mask) > 127).mean())  # the object's share of its crop
            boxes.append(_box_iou(crop.bbox_xyxy, ref.bbox_xyxy))  # the crop the ground-truth mask would give
            x0, y0, x1, y1 = (int(round(v)) for v in crop.bbox_xyxy)
            inside.append(g[max(y0, 0):y1, max(x0, 0):x1].sum() / g.sum())  # the object within the crop
    ious, boxes, inside = np.array(ious), np.array(boxes), np.array(inside)
    assert np.median(ious) > 0.9 and (ious > 0.8).mean() >= 0.8, np.round(ious, 3)
    assert np.median(boxes) > 0.9 and (boxes > 0.8).mean() >= 0.8, np.round(boxes, 3)
    assert np.median(inside) > 0.99 and (inside > 0.95).mean() >= 0.8, np.round(inside, 3)
    assert np.median(fill) > 0.2 and 0.03 < min(fill) and max(fill) < 0.9, np.round(fill, 3)


def _box_iou(a, b):
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    area = lambda r: (r[2] - r[0]) * (r[3] - r[1])  # noqa: E731
    return w * h / (area(a) + area(b) - w * h)


def test_category_field_end_to_end(tmp_path):
    """A car clip and an aeroplane clip through the real build (static-background masks, crops,
    SIFT SfM, QA): the release and the loader carry each clip's category."""
    import acciturn_data
    from builders.build import build

    specs = []
    for cid, mesh in (("car_a", "car:12"), ("plane_b", "airplane:12")):
        s = SyntheticClipSpec(cid, mesh=mesh, texture="instance", background="photo:coffee:1", frames=30, deg_per_frame=5.0,
                              elevation=20.0, image_size=256, seed=1)
        specs.append(dict(vars(replace(s, distance=fit_distance(s))), split="train"))
    path = tmp_path / "two.json"
    path.write_text(json.dumps({"name": "two-categories", "version": "0.1.0", "license": "CC0-1.0",
                                "config": {"crop_size": 224, "sfm": {"num_threads": 1}}, "synthetic": specs}))
    rel = build(str(path), tmp_path / "out", workers=2)
    release = acciturn_data.open_release(rel)
    videos = {v["video_id"]: v for v in release.videos.to_pylist()}
    assert videos["car_a"]["category"] == "car" and videos["plane_b"]["category"] == "airplane"
    assert videos["car_a"]["status"] == "ok", videos["car_a"]["failure_reason"]
    ok = {v["category"] for v in videos.values() if v["status"] == "ok"}
    assert release.manifest["categories"] == sorted(ok)
    cars = acciturn_data.load("train", source=rel, categories=["car"])
    assert len(cars) > 0 and {cars[i]["category"] for i in range(len(cars))} == {"car"}
    planes = acciturn_data.load("train", source=rel, categories=["airplane"])
    if videos["plane_b"]["status"] == "ok":
        assert len(planes) > 0 and {planes[i]["category"] for i in range(len(planes))} == {"airplane"}
    else:  # thin aeroplanes often fail SfM; the clip is still listed with its category and reason
        assert len(planes) == 0 and videos["plane_b"]["failure_reason"]
    res = json.loads((tmp_path / "out.work" / "car_a" / "result.json").read_text())
    assert res["gt_error_deg"]["median"] < 3.0, res["gt_error_deg"]


def test_motion_shares_choose_the_motions():
    assert {c["motion"] for c in recipe(12, frames=8, motion_shares=[0.0, 1.0, 0.0])["synthetic"]} == {"roundabout"}
    assert {c["motion"] for c in recipe(12, frames=8, motion_shares=[0.5, 0.5, 0.0])["synthetic"]} <= {"donut", "roundabout"}
    assert recipe(3, frames=8)["generator"]["motion_shares"] == [0.45, 0.4, 0.15]
    with pytest.raises(ValueError, match="motion_shares must be 3 non-negative numbers"):
        recipe(3, frames=8, motion_shares=[0.5, 0.6, 0.0])
