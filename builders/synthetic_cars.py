"""The ``synthetic-cars`` recipe: many procedural instances turning like the paper's clips.

:func:`recipe` returns a recipe dict (the format of ``builders/recipes/*.json``, with its
``synthetic`` clip list) from ``(n_instances, frames, seed)`` and a few more sizes. Each clip is
one instance (``car:<seed>`` with its own paint and photo textures) on a random motion:
``donut`` or ``roundabout`` turning 200-400° in a random direction, or ``pass`` (driving
straight across, no turn), at an elevation of 0-35°, a random start azimuth, a random square
crop of a bundled photo as background, random blur, noise and JPEG quality, and a camera
distance fitted so the object stays in the frame (:func:`builders.synthetic.fit_distance`).

Instance seeds are namespaced so that training and benchmark instances never meet: training
recipes draw from ``[0, TRAIN_SEED_LIMIT)``; the held-out benchmark (:mod:`builders.heldout`)
uses ``HELDOUT_TEST_BASE + k`` for its test images and ``HELDOUT_CALIBRATION_BASE + k`` for
its calibration images.

A recipe file may name the generator instead of listing clips::

    {"name": "synthetic-cars", "version": "0.1.0", "config": {...},
     "generator": {"name": "synthetic-cars", "n_instances": 150, "frames": 60, "seed": 0}}

:func:`expand_recipe` turns such a file into the full recipe (the other keys are kept).
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from dataclasses import asdict, replace
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from acciturn_data.config import from_dict
from acciturn_data.errors import ConfigError

from . import procedural
from .synthetic import SyntheticClipSpec, fit_distance

TRAIN_SEED_LIMIT = 1_000_000
HELDOUT_TEST_BASE = 1_000_000
HELDOUT_CALIBRATION_BASE = 2_000_000
# colour photos with few near-black regions: static-background segmentation needs contrast
BACKGROUNDS = ("astronaut", "chelsea", "coffee", "rocket", "cat", "immunohistochemistry", "stereo_motorcycle", "colorwheel")
MOTIONS = ("donut", "roundabout", "pass")
MOTION_SHARES = (0.45, 0.4, 0.15)
DEFAULT_CONFIG: Dict[str, Any] = {"segmenter": "static-background", "crop_size": 224,
                                  "sfm": {"features": "sift", "overlap": 10, "num_threads": 1}}


def train_instance_seeds(n_instances: int, seed: int = 0) -> List[int]:
    """The instance seeds of a training recipe: ``n_instances`` distinct values drawn with
    ``seed`` from ``[0, TRAIN_SEED_LIMIT)`` (disjoint from every held-out seed)."""
    if not 1 <= n_instances <= TRAIN_SEED_LIMIT:
        raise ValueError(f"n_instances must lie in 1..{TRAIN_SEED_LIMIT}, got {n_instances}")
    rng = np.random.default_rng([int(seed), 11])
    return [int(s) for s in rng.choice(TRAIN_SEED_LIMIT, size=n_instances, replace=False)]


def clip_specs(n_instances: int = 150, frames: int = 60, seed: int = 0, *, category: str = "car", image_size: int = 256,
               min_turn_deg: float = 200.0, max_turn_deg: float = 400.0,
               max_elevation_deg: float = 35.0, motion_shares: Sequence[float] = MOTION_SHARES) -> List[SyntheticClipSpec]:
    """The clips of :func:`recipe` as specs (``split`` is in :func:`recipe`'s dicts);
    ``motion_shares`` are the probabilities of donut, roundabout and pass."""
    shares = np.asarray(motion_shares, dtype=np.float64)
    if shares.shape != (3,) or (shares < 0).any() or not np.isclose(shares.sum(), 1.0):
        raise ValueError(f"motion_shares must be 3 non-negative numbers (donut, roundabout, pass) summing to 1, "
                         f"got {list(motion_shares)}")
    if category not in procedural.CATEGORIES:
        raise ValueError(f"category {category!r}: use one of {', '.join(procedural.CATEGORIES)}")
    if frames < 8:
        raise ValueError(f"frames must be at least 8 (a build drops shorter clips), got {frames}")
    rng = np.random.default_rng([int(seed), 12])
    specs = []
    for k, inst in enumerate(train_instance_seeds(n_instances, seed)):
        motion = str(rng.choice(MOTIONS, p=shares))
        direction = 1.0 if rng.random() < 0.5 else -1.0
        turn = rng.uniform(min_turn_deg, max_turn_deg)
        spec = SyntheticClipSpec(
            f"{category}_{k:04d}_{inst}", mesh=f"{category}:{inst}", texture="instance",
            background=f"photo:{BACKGROUNDS[int(rng.integers(len(BACKGROUNDS)))]}:{int(rng.integers(1 << 30))}",
            frames=frames, deg_per_frame=round(direction * turn / max(frames - 1, 1), 4),
            start_azimuth=round(rng.uniform(-180, 180), 2), elevation=round(rng.uniform(0, max_elevation_deg), 2),
            wobble=round(rng.uniform(0, 2.0), 2), motion=motion, image_size=image_size,
            fov_deg=round(rng.uniform(35, 50), 2), blur=round(rng.uniform(0, 1.0), 2) if rng.random() < 0.5 else 0.0,
            noise=round(rng.uniform(0, 6), 2), jpeg_quality=int(rng.integers(75, 96)), seed=int(rng.integers(1 << 30)),
            category=category, radius=round(rng.uniform(0.4, 0.9), 3))
        if motion == "roundabout":
            spec = replace(spec, heading=90.0 * direction)  # drive forwards along the circle
        elif motion == "pass":
            spec = replace(spec, start_azimuth=round(rng.uniform(-15, 15), 2), heading=90.0 * direction,
                           travel=round(direction * rng.uniform(0.8, 1.4), 3), deg_per_frame=0.0)
        spec = replace(spec, distance=round(fit_distance(spec) * rng.uniform(1.0, 1.1), 4))
        specs.append(spec)
    return specs


def recipe(n_instances: int = 150, frames: int = 60, seed: int = 0, *, category: str = "car", image_size: int = 256,
           val_share: float = 0.1, min_turn_deg: float = 200.0, max_turn_deg: float = 400.0,
           max_elevation_deg: float = 35.0, motion_shares: Sequence[float] = MOTION_SHARES,
           name: Optional[str] = None, version: str = "0.1.0",
           config: Optional[Dict[str, Any]] = None, stage1: Any = None) -> Dict[str, Any]:
    """A recipe dict with ``n_instances`` clips of ``frames`` frames each (see the module
    docstring); a share ``val_share`` of the instances goes to split ``val`` (for choosing
    settings), the rest to ``train``. Deterministic in all arguments."""
    if not 0.0 <= val_share < 1.0:
        raise ValueError(f"val_share must lie in [0, 1), got {val_share}")
    specs = clip_specs(n_instances, frames, seed, category=category, image_size=image_size,
                       min_turn_deg=min_turn_deg, max_turn_deg=max_turn_deg, max_elevation_deg=max_elevation_deg,
                       motion_shares=motion_shares)
    n_val = int(round(val_share * n_instances))
    val = set(np.random.default_rng([int(seed), 13]).choice(n_instances, size=n_val, replace=False).tolist()) if n_val else set()
    clips = [dict(asdict(s), split="val" if k in val else "train") for k, s in enumerate(specs)]
    params = {"name": "synthetic-cars", "n_instances": n_instances, "frames": frames, "seed": seed, "category": category,
              "image_size": image_size, "val_share": val_share, "min_turn_deg": min_turn_deg, "max_turn_deg": max_turn_deg,
              "max_elevation_deg": max_elevation_deg, "motion_shares": list(motion_shares)}
    out: Dict[str, Any] = {"name": name or ("synthetic-cars" if category == "car" else f"synthetic-{category}s"),
                           "version": version, "license": "CC0-1.0", "generator": params,
                           "config": dict(config) if config is not None else dict(DEFAULT_CONFIG), "synthetic": clips}
    if stage1 is not None:
        out["stage1"] = stage1
    return out


GENERATORS = {"synthetic-cars": recipe}


# the recipe's own keys, which a generator entry does not set
_RECIPE_KEYS = ("name", "version", "config", "stage1")


def generator_settings(fn: Any) -> type:
    """The settings of generator ``fn`` as a frozen dataclass: one field per parameter a
    ``generator`` entry may give (all but the recipe's own keys), with the parameter's
    annotation and default, so that :func:`acciturn_data.config.from_dict` checks an entry."""
    hints = typing.get_type_hints(fn)
    fields = [(p.name, hints.get(p.name, Any), dataclasses.field(default_factory=lambda d=p.default: d))
              for p in inspect.signature(fn).parameters.values() if p.name not in _RECIPE_KEYS]
    return dataclasses.make_dataclass(f"{fn.__name__}_generator", fields, frozen=True)


def expand_recipe(recipe_file: Dict[str, Any], source: str = "recipe") -> Dict[str, Any]:
    """A recipe whose ``generator`` entry names a generator, with its ``synthetic`` clips
    generated; other keys of the file (name, version, license, config, stage1) win over the
    generator's. A recipe without ``generator`` is returned unchanged. ``source`` names the
    file in error messages: an unknown generator, an unknown or mistyped parameter
    (:func:`acciturn_data.config.from_dict` against :func:`generator_settings`, with a
    did-you-mean) or a value the generator refuses is one
    :class:`~acciturn_data.errors.ConfigError` (a ``ValueError``) naming ``source``."""
    gen = recipe_file.get("generator")
    if gen is None:
        return recipe_file
    if not isinstance(gen, dict) or gen.get("name") not in GENERATORS:
        known = ", ".join(sorted(GENERATORS))
        raise ConfigError(f"{source}: 'generator' must be an object with a name out of {known}, got {gen!r}")
    fn = GENERATORS[gen["name"]]
    settings = from_dict(generator_settings(fn), {k: v for k, v in gen.items() if k != "name"}, f"{source}: generator")
    try:
        out = fn(**{f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)})
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: generator {gen['name']}: {exc}") from None
    out.update({k: v for k, v in recipe_file.items() if k not in ("generator", "synthetic")})
    return out
