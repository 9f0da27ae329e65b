"""Procedural object instances assembled from primitives: cars and aeroplanes, each fully
determined by ``(category, seed)``.

An instance is a list of :class:`Part` (box, cylinder or sphere) in the **object frame**
(see docs/conventions.md, "Object frames of the procedural categories"): x forward (towards the
front of a car, the nose of an aeroplane), y left, z up, right-handed, origin at the centre of
the instance's axis-aligned bounding box, lengths in scene units (a car is 1.55-1.85 long).
Parts carry a colour (RGB in [0, 1]) or the name of one of the instance's textures (``uint8``
RGB images: photo patches from scikit-image's bundled data blended into the part's colour; white
``rgb`` then). Every textured face group has its own patch (``paint_left`` and ``paint_right``,
each window, each tyre, each wing), so no two sides of an instance look alike to a feature
matcher; ``paint_*`` are the paint textures.

The front differs from the rear on purpose, so that one canonical frame exists: a car's cabin
sits behind the middle with a sloped windscreen in front and a steeper (or longer) rear window
behind, white headlights, a dark grille and side mirrors at the front, red tail lights at the
rear; an aeroplane has a rounded nose with cockpit windows and a tapering tail with a fin.

Nothing here imports pybullet; :mod:`builders.synthetic` turns parts into visual shapes.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

CATEGORIES = ("car", "airplane")
HOUSEHOLD = ("bottle", "mug", "ball")  # everyday objects of builders.household (which builds on this module)
TEX = 256  # texture side, pixels
COLOUR_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "cat", "hubble_deep_field", "immunohistochemistry",
                 "stereo_motorcycle", "colorwheel", "retina")
GREY_PHOTOS = ("brick", "camera", "coins", "grass", "gravel", "moon", "page", "text", "clock")
# car paints (RGB 0-1): white, silver, grey, black, red, blue, dark blue, green, yellow, orange, brown, teal
PAINTS = ((0.92, 0.92, 0.9), (0.72, 0.74, 0.76), (0.45, 0.46, 0.48), (0.12, 0.12, 0.13), (0.75, 0.1, 0.1),
          (0.15, 0.3, 0.75), (0.1, 0.14, 0.35), (0.15, 0.45, 0.2), (0.9, 0.75, 0.1), (0.9, 0.45, 0.1),
          (0.45, 0.3, 0.2), (0.1, 0.5, 0.55))
GLASS = (0.16, 0.22, 0.3)
HEADLIGHT = (1.0, 0.97, 0.78)
TAILLIGHT = (0.85, 0.04, 0.04)


@dataclass
class Part:
    """One primitive. ``kind``: ``box`` (``size`` = half extents x, y, z), ``cylinder``
    (``size`` = (radius, length), axis along the part's local z) or ``sphere`` (``size`` =
    (radius,)). ``position``: centre in the object frame; ``rpy``: roll, pitch, yaw in radians
    (part-to-object rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``)."""

    name: str
    kind: str
    size: Tuple[float, ...]
    position: Tuple[float, float, float]
    rpy: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgb: Tuple[float, float, float] = (1.0, 1.0, 1.0)
    texture: Optional[str] = None


@dataclass
class Instance:
    """A procedural object: its parts, textures by name and bounding-box half extents."""

    category: str
    seed: int
    style: str
    parts: List[Part]
    textures: Dict[str, np.ndarray] = field(default_factory=dict)
    half_extents: Tuple[float, float, float] = (0.0, 0.0, 0.0)

    def part(self, name: str) -> Part:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(f"{self.category}:{self.seed} has no part {name!r}")


def parse(mesh: str) -> Optional[Tuple[str, int]]:
    """``"car:17"`` → ``("car", 17)``; None for names that are not procedural."""
    kind, sep, value = mesh.partition(":")
    if not sep or kind not in CATEGORIES + HOUSEHOLD:
        return None
    if not value.isdigit():
        raise ValueError(f"mesh {mesh!r}: the seed after '{kind}:' must be a non-negative integer")
    return kind, int(value)


@functools.lru_cache(maxsize=None)
def _photo_array(name: str) -> np.ndarray:
    import skimage.data

    arr = getattr(skimage.data, name)()
    arr = np.asarray(arr[0] if isinstance(arr, tuple) else arr)  # stereo_motorcycle: (left, right, disparity)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    if arr.ndim == 2:
        arr = np.stack([arr] * 3, -1)
    return np.ascontiguousarray(arr[..., :3])


# photos without repetitive patterns (no text, brick, gravel, cells): distinct features for matching
PAINT_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "cat", "stereo_motorcycle", "camera", "retina")


def photo_patch(rng: np.random.Generator, size: int, photos: Tuple[str, ...] = COLOUR_PHOTOS + GREY_PHOTOS,
                min_share: float = 0.35) -> np.ndarray:
    """A random square patch (side ``min_share``-100% of the photo's short side) of a random
    bundled photo, randomly flipped, resized to ``size`` × ``size``; ``uint8`` RGB."""
    from PIL import Image

    arr = _photo_array(photos[int(rng.integers(len(photos)))])
    h, w = arr.shape[:2]
    side = int(min(h, w) * rng.uniform(min_share, 1.0))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    patch = arr[y0:y0 + side, x0:x0 + side]
    if rng.random() < 0.5:
        patch = patch[:, ::-1]
    return np.asarray(Image.fromarray(np.ascontiguousarray(patch)).resize((size, size), Image.BILINEAR))


def _paint_texture(rng: np.random.Generator, rgb: Tuple[float, float, float],
                   contrast: Tuple[float, float] = (55.0, 85.0), size: int = TEX) -> np.ndarray:
    """The paint colour plus the zero-mean detail of a photo patch, scaled to a standard
    deviation drawn from ``contrast`` (grey levels): every panel keeps its colour on average and
    carries texture for feature matching, whatever the photo's own contrast."""
    photo = photo_patch(rng, size, PAINT_PHOTOS).astype(np.float64)
    detail = photo - photo.mean(axis=(0, 1))
    detail *= rng.uniform(*contrast) / max(float(detail.std()), 1.0)
    out = 255 * np.asarray(rgb) + detail
    return np.clip(out, 0, 255).astype(np.uint8)


def _jitter(rng: np.random.Generator, rgb: Tuple[float, ...], amount: float = 0.06) -> Tuple[float, float, float]:
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0, 1)) for c in rgb)  # type: ignore[return-value]


def _finish(category: str, seed: int, style: str, parts: List[Part], textures: Dict[str, np.ndarray]) -> Instance:
    """Move the origin to the centre of the parts' bounding box and record its half extents."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p in parts:
        for corner in _corners(p):
            lo, hi = np.minimum(lo, corner), np.maximum(hi, corner)
    centre = (lo + hi) / 2
    moved = [Part(p.name, p.kind, p.size, tuple(float(v) for v in np.asarray(p.position) - centre), p.rpy, p.rgb, p.texture)
             for p in parts]
    return Instance(category, seed, style, moved, textures, tuple(float(v) for v in (hi - lo) / 2))


def _rpy_matrix(rpy: Tuple[float, float, float]) -> np.ndarray:
    from acciturn_data import so3

    return so3.rot_z(rpy[2]) @ so3.rot_y(rpy[1]) @ so3.rot_x(rpy[0])


def _corners(p: Part) -> np.ndarray:
    """Corners of the part's local bounding box in the object frame, ``(8, 3)``."""
    if p.kind == "box":
        he = np.asarray(p.size)
    elif p.kind == "cylinder":
        he = np.array([p.size[0], p.size[0], p.size[1] / 2])
    else:
        he = np.full(3, p.size[0])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return (signs * he) @ _rpy_matrix(p.rpy).T + np.asarray(p.position)


def corners(inst: Instance) -> np.ndarray:
    """Corners of every part's bounding box, ``(8 · parts, 3)``, object frame (for framing)."""
    return np.concatenate([_corners(p) for p in inst.parts])


def _slope_filler(name: str, x_top: float, z_top: float, z_bottom: float, slope: float, forward: bool,
                  half_width: float, rgb) -> Part:
    """A box whose outer face is a window sloping down from the roof edge ``(x_top, z_top)`` to
    ``z_bottom``, ``slope`` radians above horizontal, towards +x (``forward``) or -x; its
    thickness reaches back into the cabin and body, so the side shows no gap."""
    height = z_top - z_bottom
    run = height / np.tan(slope)
    length = float(np.hypot(run, height))
    thick = 0.45 * height
    sgn = 1.0 if forward else -1.0
    mid = np.array([x_top + sgn * run / 2, 0.0, (z_top + z_bottom) / 2])
    # inward normal (towards the cabin): down and backwards for the windscreen
    normal = np.array([-sgn * np.sin(slope), 0.0, -np.cos(slope)])
    centre = mid + normal * thick / 2
    pitch = slope if forward else -slope
    return Part(name, "box", (length / 2, half_width, thick / 2), tuple(centre), (0.0, float(pitch), 0.0), rgb)


def car(seed: int, with_textures: bool = True) -> Instance:
    """A car: body, cabin with windscreen / rear window / side windows, four wheels with hubs,
    head and tail lights, grille, bumpers, number plates and side mirrors. Styles: sedan,
    hatchback, suv, pickup; proportions, paint, textures and part sizes drawn from ``seed``.
    ``with_textures=False`` skips the texture images (for framing computations)."""
    rng = np.random.default_rng([int(seed), 1])
    style = ("sedan", "hatchback", "suv", "pickup")[int(rng.integers(4))]
    L = rng.uniform(1.55, 1.8)
    W = L * rng.uniform(0.4, 0.47)
    tall = style in ("suv", "pickup")
    r = L * rng.uniform(0.095, 0.115) * (1.15 if tall else 1.0)
    clear = r * rng.uniform(0.45, 0.65) * (1.25 if tall else 1.0)
    hb = L * rng.uniform(0.15, 0.19) * (1.1 if tall else 1.0)
    z0, z1 = clear, clear + hb  # body bottom, top
    hc = L * (rng.uniform(0.15, 0.19) if tall else rng.uniform(0.12, 0.16))
    roof = z1 + hc
    if style == "sedan":
        roof_len, x_roof = L * rng.uniform(0.22, 0.3), -L * rng.uniform(0.02, 0.08)
        front_slope, rear_slope = np.radians(rng.uniform(28, 40)), np.radians(rng.uniform(30, 42))
    elif style == "hatchback":
        roof_len = L * rng.uniform(0.3, 0.38)
        x_roof = -L / 2 + roof_len / 2 + L * rng.uniform(0.08, 0.12)
        front_slope, rear_slope = np.radians(rng.uniform(28, 38)), np.radians(rng.uniform(58, 70))
    elif style == "suv":
        roof_len = L * rng.uniform(0.42, 0.5)
        x_roof = -L / 2 + roof_len / 2 + L * rng.uniform(0.05, 0.07)
        front_slope, rear_slope = np.radians(rng.uniform(32, 42)), np.radians(rng.uniform(72, 80))
    else:  # pickup: short cabin ahead of the middle, a covered bed behind
        roof_len, x_roof = L * rng.uniform(0.16, 0.2), L * rng.uniform(0.0, 0.05)
        front_slope, rear_slope = np.radians(rng.uniform(35, 45)), np.radians(rng.uniform(78, 84))
    cw = W / 2 * rng.uniform(0.86, 0.92)  # cabin half width
    paint = _jitter(rng, PAINTS[int(rng.integers(len(PAINTS)))])
    xf, xr = x_roof + roof_len / 2, x_roof - roof_len / 2
    zb = (z0 + z1) / 2
    parts = [
        Part("body", "box", (L / 2, W / 2, hb / 2), (0.0, 0.0, zb), texture="paint_body"),
        # one panel per side face, each with its own texture: opposite faces never look alike
        Part("panel_left", "box", (L / 2 * 0.97, 0.004, hb / 2 * 0.9), (0.0, W / 2 + 0.004, zb), texture="paint_left"),
        Part("panel_right", "box", (L / 2 * 0.97, 0.004, hb / 2 * 0.9), (0.0, -W / 2 - 0.004, zb), texture="paint_right"),
        Part("panel_front", "box", (0.004, W / 2 * 0.95, hb / 2 * 0.9), (L / 2 + 0.004, 0.0, zb), texture="paint_front"),
        Part("panel_rear", "box", (0.004, W / 2 * 0.95, hb / 2 * 0.9), (-L / 2 - 0.004, 0.0, zb), texture="paint_rear"),
        Part("roof", "box", (roof_len / 2, cw, hc / 2), (x_roof, 0.0, z1 + hc / 2), texture="paint_roof"),
        _slope_filler("windscreen", xf, roof, z1, front_slope, True, cw * 0.999, GLASS),
        _slope_filler("rear_window", xr, roof, z1, rear_slope, False, cw * 0.999, _jitter(rng, GLASS, 0.03)),
    ]
    # side windows: two panes per side (a B-pillar between), slightly proud of the roof box
    win_h = hc * rng.uniform(0.55, 0.7)
    zw = z1 + hc * 0.5 + (hc - win_h) * 0.1
    pane = roof_len * 0.44
    for side, sy in (("left", 1.0), ("right", -1.0)):
        for k, dx in enumerate((roof_len * 0.25, -roof_len * 0.25)):
            parts.append(Part(f"side_window_{side}_{k}", "box", (pane / 2, 0.006, win_h / 2),
                              (x_roof + dx, sy * (cw + 0.004), zw), rgb=GLASS))
    for p in parts:
        if p.name in ("windscreen", "rear_window") or p.name.startswith("side_window"):
            p.texture = f"glass_{p.name}"
    # lights, grille, bumpers, plates
    lw, lh = W * rng.uniform(0.1, 0.15), hb * rng.uniform(0.15, 0.24)
    zl = z1 - hb * rng.uniform(0.22, 0.32)
    head = _jitter(rng, HEADLIGHT, 0.02)
    tail = _jitter(rng, TAILLIGHT, 0.04)
    for side, sy in (("left", 1.0), ("right", -1.0)):
        y = sy * (W / 2 - lw / 2 - W * 0.04)
        parts.append(Part(f"headlight_{side}", "box", (0.012, lw / 2, lh / 2), (L / 2 + 0.008, y, zl), rgb=head))
        parts.append(Part(f"taillight_{side}", "box", (0.012, lw * 0.6, lh * 0.45), (-L / 2 - 0.008, y, zl), rgb=tail))
        parts.append(Part(f"mirror_{side}", "box", (0.03, 0.035, 0.025),
                          (xf + hc / np.tan(front_slope) * 0.75, sy * (cw + 0.03), z1 + hc * 0.2), rgb=paint))
    parts.append(Part("grille", "box", (0.01, W * rng.uniform(0.16, 0.24), lh * 0.6), (L / 2 + 0.006, 0.0, zl - lh * 0.1),
                      rgb=(0.06, 0.06, 0.07)))
    bump_h = hb * 0.14
    for name, x in (("bumper_front", L / 2 + 0.01), ("bumper_rear", -L / 2 - 0.01)):
        parts.append(Part(name, "box", (0.02, W / 2 * 0.98, bump_h / 2), (x, 0.0, z0 + bump_h / 2 + hb * 0.05),
                          rgb=(0.15, 0.15, 0.16)))
    for name, x in (("plate_front", L / 2 + 0.033), ("plate_rear", -L / 2 - 0.033)):
        parts.append(Part(name, "box", (0.004, W * 0.11, hb * 0.07), (x, 0.0, z0 + hb * 0.3), rgb=(0.95, 0.95, 0.9)))
    if style == "pickup":
        bed_len = xr - hc / np.tan(rear_slope) + L / 2 - 0.02
        parts.append(Part("bed_cover", "box", (bed_len / 2 - 0.02, W / 2 * 0.94, 0.01),
                          (-L / 2 + bed_len / 2 + 0.02, 0.0, z1 + 0.01), rgb=(0.1, 0.1, 0.1)))
    # wheels: tyre cylinders (axis along y) with a hub disc on the outside
    wheel_w = W * rng.uniform(0.14, 0.18)
    ax_f, ax_r = L / 2 - L * rng.uniform(0.15, 0.2), -L / 2 + L * rng.uniform(0.15, 0.21)
    hub = _jitter(rng, (0.7, 0.71, 0.73), 0.15)
    for name, x in (("front", ax_f), ("rear", ax_r)):
        for side, sy in (("left", 1.0), ("right", -1.0)):
            y = sy * (W / 2 - wheel_w / 2 + 0.01)
            parts.append(Part(f"wheel_{name}_{side}", "cylinder", (r, wheel_w), (x, y, r), (np.pi / 2, 0.0, 0.0),
                              texture=f"tyre_{name}_{side}"))
            parts.append(Part(f"hub_{name}_{side}", "cylinder", (r * 0.55, 0.01), (x, y + sy * (wheel_w / 2 + 0.004), r),
                              (np.pi / 2, 0.0, 0.0), rgb=hub))
    textures = {}
    if with_textures:  # their own random stream: the geometry does not depend on them
        trng = np.random.default_rng([int(seed), 1, 1])
        for p in parts:
            if p.texture is None or p.texture in textures:
                continue
            if p.texture.startswith("paint_"):
                textures[p.texture] = _paint_texture(trng, paint)
            elif p.texture.startswith("glass_"):
                textures[p.texture] = _paint_texture(trng, p.rgb, (15.0, 25.0), TEX // 2)
            else:  # tyre
                textures[p.texture] = (30 + 0.3 * photo_patch(trng, 64, GREY_PHOTOS)).astype(np.uint8)
    for p in parts:
        if p.texture is not None:
            p.rgb = (1.0, 1.0, 1.0)  # the texture carries the colour
    return _finish("car", int(seed), style, parts, textures)


def airplane(seed: int, with_textures: bool = True) -> Instance:
    """An aeroplane: fuselage with a rounded nose, cockpit windows and a raised tail cone, swept
    wings (low or high), horizontal stabilisers, a vertical fin in a livery colour and 0, 2
    or 4 engines; all drawn from ``seed``."""
    rng = np.random.default_rng([int(seed), 2])
    Lf = rng.uniform(1.4, 1.7)
    rf = Lf * rng.uniform(0.05, 0.07)
    wing_z = -rf * 0.45 if rng.random() < 0.7 else rf * 0.6
    style = "low-wing" if wing_z < 0 else "high-wing"
    span = Lf * rng.uniform(0.85, 1.05)
    chord = Lf * rng.uniform(0.12, 0.17)
    sweep = np.radians(rng.uniform(5, 32))
    x_wing = Lf * rng.uniform(-0.06, 0.06)
    livery = _jitter(rng, PAINTS[int(rng.integers(len(PAINTS)))])
    white = _jitter(rng, (0.93, 0.93, 0.94), 0.05)
    grey = _jitter(rng, (0.75, 0.76, 0.78), 0.06)
    body_len = Lf * 0.78
    tail_len = Lf - body_len
    parts = [
        Part("fuselage", "cylinder", (rf, body_len), (0.0, 0.0, 0.0), (0.0, np.pi / 2, 0.0), white, "paint_fuselage"),
        Part("nose", "sphere", (rf * 0.99,), (body_len / 2, 0.0, 0.0), white, "paint_nose"),
        Part("tail_cone", "cylinder", (rf * 0.6, tail_len), (-body_len / 2 - tail_len / 2 + rf * 0.2, 0.0, rf * 0.3),
             (0.0, np.pi / 2 - np.radians(8), 0.0), livery, "livery_tail"),
        Part("cockpit", "box", (rf * 0.3, rf * 0.55, rf * 0.18), (body_len / 2 - rf * 0.15, 0.0, rf * 0.72),
             (0.0, np.radians(20), 0.0), rgb=GLASS),
    ]
    half = span / 2
    for side, sy in (("left", 1.0), ("right", -1.0)):
        centre = (x_wing - half / 2 * np.sin(sweep), sy * (half / 2 * np.cos(sweep) + rf * 0.3), wing_z)
        parts.append(Part(f"wing_{side}", "box", (chord / 2, half / 2, 0.02), centre, (0.0, 0.0, sy * sweep), grey,
                          f"paint_wing_{side}"))
        stab = half * rng.uniform(0.3, 0.38)
        parts.append(Part(f"stabiliser_{side}", "box", (chord * 0.3, stab / 2, 0.014),
                          (-Lf / 2 + chord * 0.35, sy * (stab / 2 + rf * 0.2), rf * 0.35), (0.0, 0.0, sy * sweep),
                          livery, f"livery_stabiliser_{side}"))
    fin_h = Lf * rng.uniform(0.14, 0.2)
    parts.append(Part("fin", "box", (chord * 0.4, 0.016, fin_h / 2), (-Lf / 2 + chord * 0.45, 0.0, rf * 0.4 + fin_h / 2),
                      (0.0, -np.radians(rng.uniform(15, 35)), 0.0), livery, "livery_fin"))
    engines = int(rng.choice([0, 2, 2, 4]))
    if engines:
        offsets = [half * 0.35] if engines == 2 else [half * 0.3, half * 0.62]
        for k, off in enumerate(offsets):
            for side, sy in (("left", 1.0), ("right", -1.0)):
                x = x_wing - off * np.sin(sweep) + chord * 0.3
                parts.append(Part(f"engine_{side}_{k}", "cylinder", (rf * 0.42, chord * 0.9),
                                  (x, sy * (off * np.cos(sweep) + rf * 0.3), wing_z - rf * 0.45),
                                  (0.0, np.pi / 2, 0.0), rgb=_jitter(rng, (0.6, 0.6, 0.62), 0.1)))
    textures = {}
    if with_textures:
        trng = np.random.default_rng([int(seed), 2, 1])
        textures = {p.texture: _paint_texture(trng, p.rgb, (35.0, 55.0)) for p in parts if p.texture}
    for p in parts:
        if p.texture is not None:
            p.rgb = (1.0, 1.0, 1.0)
    return _finish("airplane", int(seed), style, parts, textures)


def make(category: str, seed: int, with_textures: bool = True) -> Instance:
    """The instance ``(category, seed)``; see :func:`car`, :func:`airplane` and
    :mod:`builders.household` (bottle, mug, ball; built there, see :func:`builders.household.make`
    and :func:`instance`). Geometry and
    colours do not depend on ``with_textures`` (textures come from their own random stream)."""
    if category == "car":
        return car(seed, with_textures)
    if category == "airplane":
        return airplane(seed, with_textures)
    raise ValueError(f"unknown procedural category {category!r}; known: {', '.join(CATEGORIES)}")
