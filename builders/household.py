"""Low-texture, near-symmetric everyday objects assembled from primitives: the clips that
self-calibrating SfM finds hardest (few features, a silhouette that hardly changes as they turn).

* ``bottle``: a cylinder body, shoulder, neck and cap in one plain colour, with a narrow label
  band (a photo patch) on one side only;
* ``mug``: a cylinder with a handle, plain glaze with a small printed motif;
* ``ball``: a sphere in one colour with a few sparse dark marks.

Each instance is fully determined by ``(category, seed)``, in the object frame of
:mod:`builders.procedural` (x forward, y left, z up, origin at the bounding-box centre). The
plain surfaces carry faint grain (a few grey levels, as a real matte surface seen by a real
sensor) so that the marks, not the grain, are what a matcher can hold on to.
"""

from __future__ import annotations

from typing import List, Tuple

import numpy as np

from .procedural import HOUSEHOLD, TEX, Instance, Part, _finish, photo_patch

CATEGORIES = HOUSEHOLD
_COLOURS = ((0.2, 0.45, 0.25), (0.85, 0.85, 0.82), (0.55, 0.12, 0.1), (0.15, 0.25, 0.55), (0.75, 0.6, 0.2))


def _plain(rng: np.random.Generator, rgb: Tuple[float, float, float], grain: float = 3.0) -> np.ndarray:
    out = 255 * np.asarray(rgb) + rng.normal(scale=grain, size=(TEX, TEX, 1))
    return np.clip(np.broadcast_to(out, (TEX, TEX, 3)), 0, 255).astype(np.uint8)


def _with_band(rng: np.random.Generator, base: np.ndarray, width_share: float, height_share: float) -> np.ndarray:
    """``base`` with a photo patch over ``width_share`` of its width (one side of a wrapped
    cylinder) and ``height_share`` of its height, centred vertically."""
    out = base.copy()
    w, h = max(8, int(TEX * width_share)), max(8, int(TEX * height_share))
    x0, y0 = int(rng.integers(0, TEX - w)), (TEX - h) // 2
    from PIL import Image

    patch = photo_patch(rng, max(w, h))
    out[y0:y0 + h, x0:x0 + w] = np.asarray(Image.fromarray(patch).resize((w, h)))
    return out


def _with_marks(rng: np.random.Generator, base: np.ndarray, count: int, radius_px: int) -> np.ndarray:
    out = base.copy()
    yy, xx = np.mgrid[:TEX, :TEX]
    for _ in range(count):
        cy, cx, r = rng.integers(radius_px, TEX - radius_px), rng.integers(0, TEX), rng.integers(radius_px // 2, radius_px + 1)
        out[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = (25, 25, 28)
    return out


def bottle(seed: int) -> Instance:
    rng = np.random.default_rng([int(seed), 31])
    colour = _COLOURS[int(rng.integers(len(_COLOURS)))]
    r, body = rng.uniform(0.16, 0.22), rng.uniform(0.55, 0.75)
    neck_r, neck = r * rng.uniform(0.3, 0.4), rng.uniform(0.15, 0.25)
    parts: List[Part] = [
        Part("body", "cylinder", (r, body), (0.0, 0.0, body / 2), texture="label"),
        Part("shoulder", "sphere", (r,), (0.0, 0.0, body), rgb=colour),
        Part("neck", "cylinder", (neck_r, neck), (0.0, 0.0, body + r * 0.7 + neck / 2), rgb=colour),
        Part("cap", "cylinder", (neck_r * 1.15, 0.05), (0.0, 0.0, body + r * 0.7 + neck), rgb=(0.9, 0.9, 0.9)),
    ]
    label = _with_band(rng, _plain(rng, colour), width_share=rng.uniform(0.2, 0.3), height_share=0.35)
    return _finish("bottle", int(seed), "plain", parts, {"label": label})


def mug(seed: int) -> Instance:
    rng = np.random.default_rng([int(seed), 32])
    colour = _COLOURS[int(rng.integers(len(_COLOURS)))]
    r, h = rng.uniform(0.22, 0.28), rng.uniform(0.4, 0.5)
    t = 0.035
    parts: List[Part] = [
        Part("body", "cylinder", (r, h), (0.0, 0.0, h / 2), texture="glaze"),
        Part("handle_top", "box", (0.07, t, t), (-(r + 0.05), 0.0, h * 0.8), rgb=colour),
        Part("handle_bottom", "box", (0.07, t, t), (-(r + 0.05), 0.0, h * 0.25), rgb=colour),
        Part("handle_grip", "box", (t, t, h * 0.3), (-(r + 0.11), 0.0, h * 0.525), rgb=colour),
    ]
    glaze = _with_band(rng, _plain(rng, colour), width_share=rng.uniform(0.1, 0.15), height_share=0.25)
    return _finish("mug", int(seed), "plain", parts, {"glaze": glaze})


def ball(seed: int) -> Instance:
    rng = np.random.default_rng([int(seed), 33])
    colour = _COLOURS[int(rng.integers(len(_COLOURS)))]
    skin = _with_marks(rng, _plain(rng, colour), count=int(rng.integers(6, 10)), radius_px=int(TEX * 0.04))
    return _finish("ball", int(seed), "plain", [Part("ball", "sphere", (0.5,), (0.0, 0.0, 0.5), texture="skin")],
                   {"skin": skin})


def make(category: str, seed: int, with_textures: bool = True) -> Instance:
    """The instance ``(category, seed)`` of any procedural category: the household ones here,
    cars and aeroplanes by :func:`builders.procedural.make` (``with_textures`` applies to those)."""
    if category in CATEGORIES:
        return {"bottle": bottle, "mug": mug, "ball": ball}[category](seed)
    from .procedural import make as make_vehicle

    return make_vehicle(category, seed, with_textures)
