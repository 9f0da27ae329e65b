"""Synthetic turntables: objects turning in front of a static camera, rendered headless on the
CPU with pybullet's TinyRenderer, with ground truth written beside the frames.

A clip folder holds ``frames/NNNNNN.jpg`` (photo background composited behind the object),
``masks/NNNNNN.png`` (255 = object), ``background.png`` (the empty plate) and ``meta.json``:
the camera intrinsics ``K`` (pixels, origin at the top-left corner), and per frame the
ground-truth camera-from-object rotation ``R_gt`` and translation ``t_gt`` (OpenCV axes,
``X_cam = R_gt @ X_obj + t_gt``, scene units).

Objects (``mesh``): the pybullet_data meshes ``duck``, ``box``, ``ball``, ``globe`` (object
frame = the mesh file's axes, centred on its bounding box), or a procedural instance
``car:<seed>`` / ``airplane:<seed>`` built from primitives by :mod:`builders.procedural`
(object frame: x forward, y left, z up, origin at the bounding-box centre; see
docs/conventions.md). ``texture``: a photo from scikit-image's bundled data
(``photo:<name>``), ``plain:<r>,<g>,<b>`` for the low-texture case, or, for procedural
instances only, ``instance`` (the seed's own paint and photo textures); for procedural
instances a photo or plain texture replaces the paint textures (``paint_*``: body panels, roof,
fuselage, wings) only.

Motions: ``donut`` (spinning in place), ``roundabout`` (driving along a circle of ``radius``
through the origin, the object's yaw turning with its position angle; ``heading`` 90 makes a
car drive forwards on a counter-clockwise roundabout), ``pass`` (driving across the frame in a
straight line along world y, no turn). The camera sits at ``distance`` on the world's -x side at
``elevation`` degrees, looking at the origin; world z is up. An object's yaw at frame i is
``start_azimuth + i · deg_per_frame + heading`` (``pass``: no ``i`` term): at yaw 0 a car's
front points away from the camera. Background: ``photo:<name>`` (the whole photo),
``photo:<name>:<seed>`` (a seeded random square crop of it) or ``plain:<r>,<g>,<b>``. Also
wobble, image size, blur, noise, JPEG quality, seed. The same spec renders the same bytes.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from PIL import Image, ImageFilter

from acciturn_data.atomic import write_atomic
from acciturn_data.config import from_dict

from . import household, procedural
from .intrinsics import intrinsics_from_fov

MESHES: Dict[str, Dict] = {
    # mesh file in pybullet_data, half-extents after normalisation (mesh axes), and the base
    # rotation (roll, pitch, yaw) that stands the mesh up (z up)
    "duck": {"file": "duck.obj", "half_extent": [0.75, 0.75, 0.75], "rpy": [np.pi / 2, 0.0, 0.0]},
    "box": {"file": "cube.obj", "half_extent": [0.85, 0.45, 0.35], "rpy": [0.0, 0.0, 0.0]},
    "ball": {"file": "soccerball.obj", "half_extent": [0.6, 0.6, 0.6], "rpy": [0.0, 0.0, 0.0]},
    "globe": {"file": "textured_sphere_smooth.obj", "half_extent": [0.65, 0.65, 0.65], "rpy": [0.0, 0.0, 0.0]},
}
PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "colorwheel")
# TinyRenderer lighting for procedural instances (the bundled meshes keep pybullet's defaults)
PROCEDURAL_LIGHT = {"lightAmbientCoeff": 0.55, "lightDiffuseCoeff": 0.5, "lightSpecularCoeff": 0.05}


def _mesh_scale(path: Path, half_extent: List[float]) -> tuple:
    """Per-axis scale that maps the mesh's bounding box to ``half_extent`` (keeping the aspect
    ratio when all targets are equal) and the offset that centres it."""
    v = np.array([[float(x) for x in line.split()[1:4]] for line in path.read_text().splitlines() if line.startswith("v ")])
    lo, hi = v.min(0), v.max(0)
    half = (hi - lo) / 2
    target = np.asarray(half_extent, dtype=np.float64)
    scale = np.full(3, (target / half).min()) if np.allclose(target, target[0]) else target / half
    return scale.tolist(), (-(lo + hi) / 2 * scale).tolist()


@dataclass
class SyntheticClipSpec:
    """One synthetic clip. Angles in degrees; ``image_size`` in pixels (square); lengths
    (``distance``, ``travel``, ``radius``) in scene units. ``category`` defaults to the
    procedural mesh's category (``car`` for the bundled meshes) and must agree with it."""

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
    category: str = ""
    radius: float = 0.6  # circle of motion "roundabout"
    heading: float = 0.0  # added to the yaw only (not to a roundabout's position angle)

    @classmethod
    def from_dict(cls, data: Dict[str, Any], where: str = "synthetic clip") -> "SyntheticClipSpec":
        """A clip of a recipe's ``synthetic`` list (its ``split`` key, which says where the clip
        goes and not how it is rendered, left out), every key and value type checked by
        :func:`acciturn_data.config.from_dict`: a problem raises
        :class:`~acciturn_data.errors.ConfigError` naming ``where`` and the key."""
        if isinstance(data, dict):
            data = {k: v for k, v in data.items() if k != "split"}
        return from_dict(cls, data, where)

    def __post_init__(self) -> None:
        proc = procedural.parse(self.mesh)
        if proc is None and self.mesh not in MESHES:
            raise ValueError(f"clip {self.clip_id}: mesh {self.mesh!r}: use one of {', '.join(MESHES)}, "
                             f"or car:<seed> / airplane:<seed>")
        implied = proc[0] if proc else "car"
        if not self.category:
            self.category = implied
        elif proc and self.category != implied:
            raise ValueError(f"clip {self.clip_id}: category {self.category!r} contradicts mesh {self.mesh!r}")
        if self.motion not in ("donut", "roundabout", "pass"):
            raise ValueError(f"clip {self.clip_id}: motion {self.motion!r}: use donut, roundabout or pass")
        if self.texture == "instance" and not proc:
            raise ValueError(f"clip {self.clip_id}: texture 'instance' needs a procedural mesh (car:<seed>, airplane:<seed>)")


def _photo(name: str, size: int) -> Image.Image:
    return Image.fromarray(procedural._photo_array(name)).resize((size, size), Image.BICUBIC)


def background_image(spec: str, size: int) -> Image.Image:
    """The background plate: ``photo:<name>``, ``photo:<name>:<seed>`` or ``plain:<r>,<g>,<b>``."""
    kind, _, value = spec.partition(":")
    if kind == "photo":
        name, _, seed = value.partition(":")
        if not seed:
            return _photo(name, size)
        if not seed.isdigit():
            raise ValueError(f"background {spec!r}: the crop seed must be a non-negative integer")
        rng = np.random.default_rng([int(seed), 7])
        return Image.fromarray(procedural.photo_patch(rng, size, (name,), min_share=0.5))
    if kind == "plain":
        return Image.new("RGB", (size, size), _rgb(spec, value))
    raise ValueError(f"background {spec!r}: use photo:<name>, photo:<name>:<seed> or plain:<r>,<g>,<b>")


def _rgb(spec: str, value: str) -> Tuple[int, int, int]:
    try:
        rgb = tuple(int(v) for v in value.split(","))
    except ValueError:
        rgb = ()
    if len(rgb) != 3 or not all(0 <= v <= 255 for v in rgb):
        raise ValueError(f"{spec!r}: expected plain:<r>,<g>,<b> with integers 0-255")
    return rgb  # type: ignore[return-value]


def _texture_image(spec: str, size: int = 512) -> Image.Image:
    kind, _, value = spec.partition(":")
    if kind == "photo":
        return _photo(value, size)
    if kind == "plain":
        return Image.new("RGB", (64, 64), _rgb(spec, value))
    raise ValueError(f"texture {spec!r}: use photo:<name> or plain:<r>,<g>,<b>")


def intrinsics(size: int, fov_deg: float) -> np.ndarray:
    """K of a square ``size``-pixel render with horizontal FOV ``fov_deg`` (:func:`intrinsics_from_fov`)."""
    return intrinsics_from_fov(size, size, fov_deg)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera rotation in OpenCV axes (rows: right, down, forward), world z up."""
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return np.stack([r, d, f])


def camera(spec: SyntheticClipSpec) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K, R_cw, t_cw)``: intrinsics and the world-to-camera transform of the clip's camera."""
    e = np.radians(spec.elevation)
    eye = spec.distance * np.array([-np.cos(e), 0.0, np.sin(e)])  # on the -x side, looking at the origin
    R_cw = _look_at(eye, np.zeros(3))
    return intrinsics(spec.image_size, spec.fov_deg), R_cw, -R_cw @ eye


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


def object_poses(spec: SyntheticClipSpec) -> List[Tuple[np.ndarray, np.ndarray]]:
    """``(world_from_object rotation, position)`` per frame (see the module docstring)."""
    from acciturn_data import so3

    poses = []
    for i in range(spec.frames):
        angle = np.radians(spec.start_azimuth + i * (spec.deg_per_frame if spec.motion != "pass" else 0.0))
        yaw = angle + np.radians(spec.heading)
        wob = np.radians(spec.wobble) * np.sin(2 * np.pi * i / 37.0)
        R = so3.rot_z(yaw) @ so3.rot_x(wob) @ so3.rot_y(0.5 * wob)
        if spec.motion == "donut":
            pos = np.zeros(3)
        elif spec.motion == "roundabout":
            pos = spec.radius * np.array([np.cos(angle), np.sin(angle), 0.0]) - [spec.radius, 0, 0]
        else:  # pass
            s = spec.travel * (i / max(spec.frames - 1, 1) - 0.5)
            pos = np.array([0.0, s, 0.0])
        poses.append((R, pos))
    return poses


def _quat_xyzw(R: np.ndarray) -> List[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()


class _Scene:
    """One object in its own pybullet DIRECT client. ``base``: the rotation from the object
    frame to the pybullet body frame's content (the mesh's stand-up rotation; identity for
    procedural instances), so a body orientation ``R_wo @ base`` poses the object at ``R_wo``."""

    def __init__(self, mesh: str, texture: str, work: Path) -> None:
        import pybullet as p
        import pybullet_data

        from acciturn_data import so3

        self.p = p
        self.cid = p.connect(p.DIRECT)
        proc = procedural.parse(mesh)
        try:
            if proc is None:
                info = MESHES[mesh]
                self.base = so3.rot_z(info["rpy"][2]) @ so3.rot_y(info["rpy"][1]) @ so3.rot_x(info["rpy"][0])
                mesh_path = Path(pybullet_data.getDataPath()) / info["file"]
                scale, offset = _mesh_scale(mesh_path, info["half_extent"])
                vis = p.createVisualShape(p.GEOM_MESH, fileName=str(mesh_path), meshScale=scale,
                                          visualFramePosition=offset, physicsClientId=self.cid)
                self.body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vis, physicsClientId=self.cid)
                tex_path = work / "texture.png"
                _texture_image(texture).save(tex_path)
                tex = p.loadTexture(str(tex_path), physicsClientId=self.cid)
                p.changeVisualShape(self.body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=self.cid)
                self.light: Dict[str, float] = {}
                self.instance: Optional[procedural.Instance] = None
            else:
                self.base = np.eye(3)
                self.instance = household.make(*proc)
                self.body = self._assemble(self.instance, texture, work)
                self.light = dict(PROCEDURAL_LIGHT)
        except Exception:
            p.disconnect(self.cid)
            raise

    def _assemble(self, inst: procedural.Instance, texture: str, work: Path) -> int:
        p, cid = self.p, self.cid
        shapes = []
        for part in inst.parts:
            if part.kind == "box":
                shapes.append(p.createVisualShape(p.GEOM_BOX, halfExtents=list(part.size), physicsClientId=cid))
            elif part.kind == "cylinder":
                shapes.append(p.createVisualShape(p.GEOM_CYLINDER, radius=part.size[0], length=part.size[1], physicsClientId=cid))
            else:
                shapes.append(p.createVisualShape(p.GEOM_SPHERE, radius=part.size[0], physicsClientId=cid))
        n = len(shapes)
        body = p.createMultiBody(
            baseMass=0, baseVisualShapeIndex=-1, linkMasses=[0] * n, linkCollisionShapeIndices=[-1] * n,
            linkVisualShapeIndices=shapes, linkPositions=[list(q.position) for q in inst.parts],
            linkOrientations=[p.getQuaternionFromEuler(list(q.rpy)) for q in inst.parts],
            linkInertialFramePositions=[[0, 0, 0]] * n, linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
            linkParentIndices=[0] * n, linkJointTypes=[p.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n,
            physicsClientId=cid)
        textures = dict(inst.textures)
        if texture != "instance":  # a photo / plain paint for the body panels
            panel = np.asarray(_texture_image(texture, procedural.TEX).convert("RGB"))
            for key in textures:
                if key.startswith("paint_"):
                    textures[key] = panel
        tex_ids = {}
        for key, arr in textures.items():
            path = work / f"{key}.png"
            Image.fromarray(arr).save(path, compress_level=0)  # a temporary file: speed over size
            tex_ids[key] = p.loadTexture(str(path), physicsClientId=cid)
        for k, part in enumerate(inst.parts):
            kw = {"textureUniqueId": tex_ids[part.texture]} if part.texture else {}
            p.changeVisualShape(body, k, rgbaColor=[*part.rgb, 1.0], physicsClientId=cid, **kw)
        return body

    def render(self, R_wo: np.ndarray, pos: np.ndarray, view: List[float], proj: List[float], size: int,
               light_dir: Sequence[float]) -> Tuple[np.ndarray, np.ndarray]:
        """Pose the object (world_from_object ``R_wo``, position ``pos``) and render:
        ``(rgb float32 (size, size, 3), mask bool (size, size))``."""
        p = self.p
        p.resetBasePositionAndOrientation(self.body, list(map(float, pos)), _quat_xyzw(R_wo @ self.base), physicsClientId=self.cid)
        _, _, rgba, _, seg = p.getCameraImage(size, size, viewMatrix=view, projectionMatrix=proj,
                                              renderer=p.ER_TINY_RENDERER, lightDirection=list(light_dir),
                                              shadow=0, physicsClientId=self.cid, **self.light)
        rgb = np.asarray(rgba, dtype=np.float32).reshape(size, size, 4)[..., :3]
        return rgb, np.asarray(seg).reshape(size, size) == self.body

    def close(self) -> None:
        self.p.disconnect(self.cid)


def _finish_frame(img: np.ndarray, rng: np.random.Generator, noise: float, blur: float) -> Image.Image:
    if noise > 0:
        img = img + rng.normal(scale=noise, size=img.shape)
    frame = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))
    return frame.filter(ImageFilter.GaussianBlur(blur)) if blur > 0 else frame


def render_clip(spec: SyntheticClipSpec, out_dir: "str | Path") -> Path:
    """Render ``spec`` into ``out_dir`` (see the module docstring) and return it."""
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(spec.seed)
    size = spec.image_size
    K, R_cw, t_cw = camera(spec)
    bg = background_image(spec.background, size)
    bg.save(out / "background.png")
    bg_arr = np.asarray(bg, dtype=np.float32)
    view, proj = _gl_view(R_cw, t_cw), _gl_projection(K, size)
    R_gt, t_gt = [], []
    with tempfile.TemporaryDirectory() as tmp:
        # the bundled meshes keep their texture.png in the clip folder, as before
        scene = _Scene(spec.mesh, spec.texture, out if procedural.parse(spec.mesh) is None else Path(tmp))
        try:
            for i, (R_wo, pos) in enumerate(object_poses(spec)):
                rgb, mask = scene.render(R_wo, pos, view, proj, size, [-1, -0.5, 2])
                frame = _finish_frame(np.where(mask[..., None], rgb, bg_arr), rng, spec.noise, spec.blur)
                frame.save(out / "frames" / f"{i:06d}.jpg", quality=spec.jpeg_quality)
                Image.fromarray(mask.astype(np.uint8) * 255).save(out / "masks" / f"{i:06d}.png")
                R_gt.append((R_cw @ R_wo @ scene.base).tolist())  # camera-from-object
                t_gt.append((R_cw @ pos + t_cw).tolist())
        finally:
            scene.close()
    meta = {"spec": asdict(spec), "K": K.tolist(), "R_gt": R_gt, "t_gt": t_gt,
            "frames": [f"{i:06d}.jpg" for i in range(spec.frames)]}
    write_atomic(out / "meta.json", json.dumps(meta))  # last: a clip with meta.json is complete
    return out


def render_views(mesh: str, texture: str, R_co: np.ndarray, distance: np.ndarray, size: int, fov_deg: float,
                 light_dirs: np.ndarray) -> List[Tuple[np.ndarray, np.ndarray]]:
    """Single views of one object: for each camera-from-object rotation ``R_co[k]`` (OpenCV
    axes) the object's origin sits on the optical axis at depth ``distance[k]``
    (``t = (0, 0, distance)``), lit from ``light_dirs[k]`` (camera axes). Returns
    ``(rgb float32 (size, size, 3) on black, mask bool)`` per view."""
    K = intrinsics(size, fov_deg)
    view, proj = _gl_view(np.eye(3), np.zeros(3)), _gl_projection(K, size)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        scene = _Scene(mesh, texture, Path(tmp))
        try:
            for R, d, light in zip(np.asarray(R_co), np.asarray(distance), np.asarray(light_dirs)):
                # the world is the camera frame here, so the body's world pose is camera-from-object
                out.append(scene.render(R @ scene.base.T, np.array([0.0, 0.0, float(d)]), view, proj, size, light))
        finally:
            scene.close()
    return out


def fit_distance(spec: SyntheticClipSpec, margin: float = 0.08, lo: float = 1.5, hi: float = 30.0) -> float:
    """The smallest camera distance at which every frame of ``spec`` (a procedural instance)
    projects inside the image with ``margin`` (share of the image side) to spare; the
    bounding-box corners of the parts are projected, so the fit is conservative."""
    from dataclasses import replace

    proc = procedural.parse(spec.mesh)
    if proc is None:
        raise ValueError(f"fit_distance needs a procedural mesh, got {spec.mesh!r}")
    pts = procedural.corners(household.make(*proc, with_textures=False))
    world = np.stack([pts @ R_wo.T + pos for R_wo, pos in object_poses(spec)])  # (frames, points, 3)
    K, R_cw, _ = camera(spec)
    cam_dir = camera(replace(spec, distance=1.0))[2]  # t_cw is proportional to the distance
    Xr = world @ R_cw.T

    def fits(d: float) -> bool:
        X = Xr + d * cam_dir
        if (X[..., 2] <= 0.05).any():
            return False
        uv = X[..., :2] / X[..., 2:] * K[0, 0] + K[0, 2]
        return bool(uv.min() >= margin * spec.image_size and uv.max() <= (1 - margin) * spec.image_size)

    if not fits(hi):
        raise ValueError(f"clip {spec.clip_id}: does not fit the image even at distance {hi}")
    for _ in range(24):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    return round(hi, 4)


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
