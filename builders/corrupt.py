"""Controlled corruption of training clips' SfM rotations, for studying the calibration filter.

A recipe (or :func:`builders.build.build`) may carry::

    "corrupt": {"share": 0.3, "kinds": ["flip", "scale", "noise"], "seed": 0}

After SfM and QA, ``round(share · n)`` of the ``n`` ok clips of split ``train`` (``splits``
changes which splits are eligible) are drawn with ``seed``, each gets one kind (drawn from
``kinds``), and its ``R_sfm`` rotations (camera-from-object, OpenCV axes, the clip's arbitrary
SfM frame on the right: ``R_sfm_i = R_true_i · S``) are rewritten:

* ``flip`` — front/rear confusion on part of the clip: a contiguous run of 30-60% of the
  frames (at the start or the end) becomes ``R_i · Rot(u, 180°)``, ``u`` the clip's turn axis
  in the SfM frame (the mean rotation axis of ``R_0ᵀ R_i``);
* ``scale`` — a turn of the wrong size: ``R_i = R_0 · exp(s · Σ_k log(R_{k-1}ᵀ R_k))`` (the
  turn so far, unwrapped past 180°) with ``s`` drawn from [0.4, 0.7] or [1.5, 2.2];
* ``noise`` — per-frame random rotations: ``R_i · exp(ε_i)``, ``ε_i`` isotropic Gaussian with
  a per-clip standard deviation drawn from [15°, 30°] per axis.

The result names every corrupted clip with its kind and parameters (:func:`corrupt_entries`);
the build writes it to ``<work>/corruption.json`` and into the release's build config
(``manifest.json`` → ``build.config.corruption``), which calibrated versions of the release
keep. ``R_gt`` is never touched. The same entries and settings give the same result.
:func:`corrupt_release` writes a corrupted copy of an existing (uncalibrated) release, e.g. one of
:func:`acciturn_data.testing.make_release`, for the same study on other images.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Literal, Mapping, Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from acciturn_data import so3
from acciturn_data.config import from_dict
from acciturn_data.writer import VideoEntry


KINDS = ("flip", "scale", "noise")
Kind = Literal["flip", "scale", "noise"]


@dataclass(frozen=True)
class CorruptSpec:
    """A recipe's ``corrupt`` settings: the ``share`` of the clips of ``splits`` whose SfM
    rotations are rewritten, with kinds drawn from ``kinds``, seeded by ``seed``."""

    share: float = 0.3
    kinds: Tuple[Kind, ...] = KINDS
    seed: int = 0
    splits: Tuple[str, ...] = ("train",)

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"share must be a number in [0, 1], got {self.share!r}")
        if not self.kinds:
            raise ValueError(f"kinds must be a non-empty list out of {', '.join(KINDS)}")
        if self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not self.splits:
            raise ValueError("splits must be a non-empty list of split names")


def check_spec(spec: Any, source: str = "recipe") -> Dict[str, Any]:
    """The corruption settings with defaults filled in, checked by
    :func:`acciturn_data.config.from_dict` (:class:`CorruptSpec`); a
    :class:`~acciturn_data.errors.ConfigError` (a ``ValueError``) naming ``source`` otherwise."""
    cfg = from_dict(CorruptSpec, spec, f"{source}: corrupt")
    return {"share": float(cfg.share), "kinds": list(cfg.kinds), "seed": cfg.seed, "splits": list(cfg.splits)}


def turn_axis(R: np.ndarray) -> np.ndarray:
    """Unit turn axis, in the clip's SfM (object) frame, of rotations ``R`` ``(N, 3, 3)``
    (:func:`acciturn_data.so3.turn_axis`)."""
    return so3.turn_axis(R)


def _flip(R: np.ndarray, rng: np.random.Generator) -> Tuple[np.ndarray, Dict[str, Any]]:
    n = len(R)
    k = max(1, int(round(rng.uniform(0.3, 0.6) * n)))
    at_end = bool(rng.random() < 0.5)
    sel = np.arange(n - k, n) if at_end else np.arange(k)
    F = so3.matrix_from_axis_angle(np.pi * turn_axis(R))
    out = R.copy()
    out[sel] = R[sel] @ F
    return out, {"frames": [int(sel[0]), int(sel[-1]) + 1], "share": k / n}


def _scale(R: np.ndarray, rng: np.random.Generator) -> Tuple[np.ndarray, Dict[str, Any]]:
    s = float(rng.uniform(0.4, 0.7) if rng.random() < 0.5 else rng.uniform(1.5, 2.2))
    steps = Rotation.from_matrix(np.einsum("nji,njk->nik", R[:-1], R[1:])).as_rotvec()  # R_{i-1}ᵀ R_i
    turned = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])  # unwrapped past 180°
    return R[0] @ so3.matrix_from_axis_angle(s * turned), {"scale": s}


def _noise(R: np.ndarray, rng: np.random.Generator) -> Tuple[np.ndarray, Dict[str, Any]]:
    sigma = float(rng.uniform(15.0, 30.0))
    eps = np.deg2rad(sigma) * rng.standard_normal((len(R), 3))
    return R @ so3.matrix_from_axis_angle(eps), {"sigma_deg": sigma}


_APPLY = {"flip": _flip, "scale": _scale, "noise": _noise}


def corrupt_rotations(R: np.ndarray, kind: str, rng: np.random.Generator) -> Tuple[np.ndarray, Dict[str, Any]]:
    """``R`` ``(N, 3, 3)`` corrupted by ``kind`` (see the module docstring) and its parameters."""
    if kind not in _APPLY:
        raise ValueError(f"corruption kind {kind!r}: use one of {', '.join(KINDS)}")
    out, params = _APPLY[kind](np.asarray(R, dtype=np.float64), rng)
    return so3.project_to_so3(out), params


def corrupt_entries(entries: List[VideoEntry], spec: Optional[Mapping[str, Any]]) -> Tuple[List[VideoEntry], Optional[Dict[str, Any]]]:
    """The entries with a share of eligible clips corrupted, and the record naming them
    (``settings``, ``eligible`` clip ids, ``clips``: clip id → kind and parameters). ``spec``
    None: the entries unchanged and None."""
    if spec is None:
        return entries, None
    settings = check_spec(spec)
    eligible = [e.video_id for e in entries if e.status == "ok" and e.split in settings["splits"] and len(e.frames) >= 2]
    rng = np.random.default_rng([settings["seed"], 31])
    n = int(round(settings["share"] * len(eligible)))
    chosen = sorted(rng.choice(len(eligible), size=n, replace=False).tolist()) if n else []
    plan: Dict[str, Dict[str, Any]] = {}
    for k in chosen:
        vid = eligible[k]
        plan[vid] = {"kind": settings["kinds"][int(rng.integers(len(settings["kinds"])))],
                     "seed": int(rng.integers(1 << 31))}
    out = []
    for e in entries:
        if e.video_id not in plan:
            out.append(e)
            continue
        R = np.stack([f.R_sfm for f in e.frames])
        R_new, params = corrupt_rotations(R, plan[e.video_id]["kind"], np.random.default_rng(plan[e.video_id]["seed"]))
        plan[e.video_id].update(params)
        out.append(replace(e, frames=[replace(f, R_sfm=r) for f, r in zip(e.frames, R_new)]))
    return out, {"settings": settings, "eligible": eligible, "clips": plan}


def corrupt_release(source: str, out_dir: "str | Path", spec: Mapping[str, Any], *,
                    overwrite: bool = False) -> Tuple[Path, Dict[str, Any]]:
    """Write a copy of release ``source`` to ``out_dir`` with the clips that :func:`corrupt_entries`
    draws under ``spec`` corrupted (their ``R_sfm`` only; images, masks and ``R_gt`` are kept),
    named ``<name>-corrupted``, uncalibrated, with the record in its build config
    (``manifest.json`` → ``build.config.corruption``); returns the path and the record.
    ``out_dir`` follows :func:`acciturn_data.outputs.check_output`."""
    from acciturn_data import load, open_release
    from acciturn_data.outputs import check_output
    from acciturn_data.partition import group_positions
    from acciturn_data.writer import write_release

    from .records import clip_fields, release_frames

    settings = check_spec(spec, source=str(source))
    check_output(out_dir, "release", overwrite=overwrite, inputs=[source] if Path(str(source)).exists() else [])
    release = open_release(source)
    ds = load(split=None, source=source)
    groups = group_positions(ds.video_ids)
    entries = [VideoEntry(**clip_fields(v), frames=release_frames(ds, groups[v["video_id"]]) if v["status"] == "ok" else [])
               for v in release.videos.to_pylist()]
    entries, record = corrupt_entries(entries, settings)
    config = {k: v for k, v in release.manifest["build"]["config"].items() if k != "calibration"}
    path = write_release(out_dir, entries, name=f"{release.name}-corrupted", version=release.version,
                         build_config=dict(config, corruption=record), license=release.manifest.get("license"),
                         overwrite=overwrite)
    return Path(path), record
