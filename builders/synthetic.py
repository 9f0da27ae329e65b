"""Synthetic turntables: textured meshes turning in front of a static camera, rendered
headless on the CPU with pybullet's TinyRenderer, with ground truth written beside the frames.

A clip folder holds ``frames/NNNNNN.jpg`` (photo background composited behind the object),
``masks/NNNNNN.png`` (255 = object), ``background.png`` (the empty plate) and ``meta.json``:
the camera intrinsics ``K`` (pixels, origin at the top-left corner), and per frame the
ground-truth camera-from-object rotation ``R_gt`` (OpenCV axes, object = the mesh's own frame).

Motions: ``donut`` (spinning in place), ``roundabout`` (driving along an arc, turning with it),
``pass`` (driving across the frame in a straight line, no turn). Options: mesh, texture (a
photo from scikit-image's bundled data, or ``plain:<r>,<g>,<b>`` for the low-texture case),
total turn, degrees per frame, elevation, wobble, image size, background photo, blur, noise,
JPEG quality, seed. The same spec renders the same bytes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
from PIL import Image, ImageFilter

MESHES: Dict[str, Dict] = {
    # mesh file in pybullet_data, half-extents after normalisation (mesh axes), and the base
    # rotation (roll, pitch, yaw) that stands the mesh up (z up)
    "duck": {"file": "duck.obj", "half_extent": [0.75, 0.75, 0.75], "rpy": [np.pi / 2, 0.0, 0.0]},
    "box": {"file": "cube.obj", "half_extent": [0.85, 0.45, 0.35], "rpy": [0.0, 0.0, 0.0]},
    "ball": {"file": "soccerball.obj", "half_extent": [0.6, 0.6, 0.6], "rpy": [0.0, 0.0, 0.0]},
    "globe": {"file": "textured_sphere_smooth.obj", "half_extent": [0.65, 0.65, 0.65], "rpy": [0.0, 0.0, 0.0]},
}


def _mesh_scale(path: Path, half_extent: List[float]) -> tuple:
    """Per-axis scale that maps the mesh's bounding box to ``half_extent`` (keeping the aspect
    ratio when all targets are equal) and the offset that centres it."""
    v = np.array([[float(x) for x in line.split()[1:4]] for line in path.read_text().splitlines() if line.startswith("v ")])
    lo, hi = v.min(0), v.max(0)
    half = (hi - lo) / 2
    target = np.asarray(half_extent, dtype=np.float64)
    scale = np.full(3, (target / half).min()) if np.allclose(target, target[0]) else target / half
    return scale.tolist(), (-(lo + hi) / 2 * scale).tolist()
PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "colorwheel")


@dataclass
class SyntheticClipSpec:
    """One synthetic clip. Angles in degrees; ``image_size`` in pixels (square)."""

    clip_id: str
    mesh: str = "duck"
    texture: str = "photo:astronaut"
    background: str = "photo:coffee"
    frames: int = 100
    deg_per_frame: float = 3.0
    start_azimuth: float = 0.0
    elevation: float = 20.0
    wobble: float = 0.0
    motion: str = "donut"
    image_size: int = 384
    fov_deg: float = 40.0
    distance: float = 3.2
    travel: float = 1.6  # length of the straight path of motion "pass"
    blur: float = 0.0
    noise: float = 0.0
    jpeg_quality: int = 95
    seed: int = 0
    category: str = "car"


def _photo(name: str, size: int) -> Image.Image:
    import skimage.data

    arr = getattr(skimage.data, name)()
    if arr.ndim == 2:
        arr = np.stack([arr] * 3, -1)
    return Image.fromarray(arr[..., :3]).resize((size, size), Image.BICUBIC)


def _texture_image(spec: str, work: Path) -> Path:
    path = work / "texture.png"
    kind, _, value = spec.partition(":")
    if kind == "photo":
        _photo(value, 512).save(path)
    elif kind == "plain":
        rgb = tuple(int(v) for v in value.split(","))
        Image.new("RGB", (64, 64), rgb).save(path)
    else:
        raise ValueError(f"texture {spec!r}: use photo:<name> or plain:<r>,<g>,<b>")
    return path


def intrinsics(size: int, fov_deg: float) -> np.ndarray:
    f = size / 2 / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera rotation in OpenCV axes (rows: right, down, forward), world z up."""
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return np.stack([r, d, f])


def _gl_projection(K: np.ndarray, size: int, near: float = 0.1, far: float = 50.0) -> List[float]:
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / size
    P[1, 1] = 2 * fy / size
    P[0, 2] = 1 - 2 * cx / size
    P[1, 2] = 2 * cy / size - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1
    return P.T.reshape(-1).tolist()  # column-major


def _gl_view(R_cw: np.ndarray, t_cw: np.ndarray) -> List[float]:
    flip = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes -> OpenGL camera axes
    V = np.eye(4)
    V[:3, :3] = flip @ R_cw
    V[:3, 3] = flip @ t_cw
    return V.T.reshape(-1).tolist()


def _object_poses(spec: SyntheticClipSpec) -> List[tuple]:
    """(world_from_object rotation, position) per frame."""
    from acciturn_data import so3

    poses = []
    for i in range(spec.frames):
        yaw = np.radians(spec.start_azimuth + i * (spec.deg_per_frame if spec.motion != "pass" else 0.0))
        wob = np.radians(spec.wobble) * np.sin(2 * np.pi * i / 37.0)
        R = so3.rot_z(yaw) @ so3.rot_x(wob) @ so3.rot_y(0.5 * wob)
        if spec.motion == "donut":
            pos = np.zeros(3)
        elif spec.motion == "roundabout":
            radius = 0.6
            pos = radius * np.array([np.cos(yaw), np.sin(yaw), 0.0]) - [radius, 0, 0]
        elif spec.motion == "pass":
            s = spec.travel * (i / max(spec.frames - 1, 1) - 0.5)
            pos = np.array([0.0, s, 0.0])
        else:
            raise ValueError(f"motion {spec.motion!r}: use donut, roundabout or pass")
        poses.append((R, pos))
    return poses


def render_clip(spec: SyntheticClipSpec, out_dir: "str | Path") -> Path:
    """Render ``spec`` into ``out_dir`` (see the module docstring) and return it."""
    import pybullet as p
    import pybullet_data

    from acciturn_data import so3

    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(spec.seed)
    size = spec.image_size
    K = intrinsics(size, spec.fov_deg)
    e = np.radians(spec.elevation)
    eye = spec.distance * np.array([-np.cos(e), 0.0, np.sin(e)])  # camera on the -x side, looking at the origin
    R_cw = _look_at(eye, np.zeros(3))
    t_cw = -R_cw @ eye
    cid = p.connect(p.DIRECT)
    try:
        mesh = MESHES[spec.mesh]
        base = so3.rot_z(mesh["rpy"][2]) @ so3.rot_y(mesh["rpy"][1]) @ so3.rot_x(mesh["rpy"][0])
        mesh_path = Path(pybullet_data.getDataPath()) / mesh["file"]
        scale, offset = _mesh_scale(mesh_path, mesh["half_extent"])
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(mesh_path), meshScale=scale, visualFramePosition=offset,
                                  physicsClientId=cid)
        body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vis, physicsClientId=cid)
        tex = p.loadTexture(str(_texture_image(spec.texture, out)), physicsClientId=cid)
        p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
        bg = _photo(spec.background.partition(":")[2], size) if spec.background.startswith("photo:") \
            else Image.new("RGB", (size, size), (90, 90, 90))
        bg.save(out / "background.png")
        bg_arr = np.asarray(bg, dtype=np.float32)
        view, proj = _gl_view(R_cw, t_cw), _gl_projection(K, size)
        R_gt = []
        for i, (R_wo, pos) in enumerate(_object_poses(spec)):
            R_mesh = R_wo @ base  # world_from_mesh
            quat = _quat_xyzw(R_mesh)
            p.resetBasePositionAndOrientation(body, pos.tolist(), quat, physicsClientId=cid)
            _, _, rgba, _, seg = p.getCameraImage(size, size, viewMatrix=view, projectionMatrix=proj,
                                                  renderer=p.ER_TINY_RENDERER, lightDirection=[-1, -0.5, 2],
                                                  shadow=0, physicsClientId=cid)
            rgb = np.asarray(rgba, dtype=np.float32).reshape(size, size, 4)[..., :3]
            mask = np.asarray(seg).reshape(size, size) == body
            img = np.where(mask[..., None], rgb, bg_arr)
            if spec.noise > 0:
                img = img + rng.normal(scale=spec.noise, size=img.shape)
            frame = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))
            if spec.blur > 0:
                frame = frame.filter(ImageFilter.GaussianBlur(spec.blur))
            frame.save(out / "frames" / f"{i:06d}.jpg", quality=spec.jpeg_quality)
            Image.fromarray(mask.astype(np.uint8) * 255).save(out / "masks" / f"{i:06d}.png")
            R_gt.append((R_cw @ R_mesh).tolist())  # camera-from-mesh
    finally:
        p.disconnect(cid)
    meta = {"spec": asdict(spec), "K": K.tolist(), "R_gt": R_gt, "frames": [f"{i:06d}.jpg" for i in range(spec.frames)]}
    (out / "meta.json").write_text(json.dumps(meta))
    return out


def _quat_xyzw(R: np.ndarray) -> List[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()


def mini_specs(seed: int = 0, frames: int = 60, size: int = 256) -> List[SyntheticClipSpec]:
    """The ``synthetic-mini`` recipe: three textured meshes and motions, one low-texture clip."""
    return [
        SyntheticClipSpec("duck_donut", mesh="duck", texture="photo:astronaut", background="photo:coffee", frames=frames,
                          image_size=size, seed=seed, elevation=20),
        SyntheticClipSpec("box_roundabout", mesh="box", texture="photo:chelsea", background="photo:rocket", frames=frames,
                          motion="roundabout", image_size=size, seed=seed + 1, elevation=25, wobble=2.0),
        SyntheticClipSpec("globe_donut", mesh="globe", texture="photo:rocket", background="photo:astronaut", frames=frames,
                          image_size=size, seed=seed + 2, elevation=15),
        SyntheticClipSpec("duck_plain", mesh="duck", texture="plain:180,170,60", background="photo:coffee", frames=frames,
                          image_size=size, seed=seed + 3, elevation=20),
    ]
