"""Helpers shared by the test files: file hashes of a folder, the CLI in a subprocess, the
smallest training configuration that runs, and a synthetic COLMAP reconstruction."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, Optional

from acciturn_data.hashing import sha256_file

# the smallest baseline run: a few steps of a random-init ResNet-18 on 32 px crops
TINY_TRAIN: Dict[str, Any] = {"backbone": "resnet18", "init": "random", "image_size": 32, "batch_size": 4,
                              "num_workers": 0, "epochs": 1, "steps_per_epoch": 3, "checkpoint_every": 0, "lr": 1e-3}


def tiny_train(**changes: Any) -> Dict[str, Any]:
    """:data:`TINY_TRAIN` with ``changes``."""
    return {**TINY_TRAIN, **changes}


def file_hashes(root: "str | os.PathLike") -> Dict[str, str]:
    """sha256 of every file below ``root``, by path relative to it (POSIX separators)."""
    return {p.relative_to(root).as_posix(): sha256_file(p) for p in sorted(Path(root).rglob("*")) if p.is_file()}


def run_cli(*args: Any, env: Optional[Dict[str, str]] = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """``acciturn ARGS`` (``python -m acciturn_data.cli``) in a fresh process, output captured as
    text; ``env`` adds to the current environment."""
    return subprocess.run([sys.executable, "-m", "acciturn_data.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def read_manifest(release: "str | os.PathLike") -> Dict[str, Any]:
    """The release's ``manifest.json`` as a dict."""
    import json

    return json.loads((Path(release) / "manifest.json").read_text())


def manifest_entry(release: "str | os.PathLike", path: str) -> Dict[str, Any]:
    """The manifest's entry (``path``, ``size``, ``sha256``, ``role``) of the file ``path``."""
    return next(e for e in read_manifest(release)["files"] if e["path"] == path)


def synthetic_reconstruction(num_points: int = 200, focal_px: float = 300.0, num_views: int = 12, size_px: int = 224,
                             pinhole: bool = False):
    """A noise-free ``pycolmap.Reconstruction`` (pycolmap's synthetic dataset, seeded): one
    SIMPLE_PINHOLE camera (PINHOLE with ``fx = fy`` when ``pinhole``, as a given camera is) of
    ``focal_px`` and ``size_px`` square frames (principal point at the centre), ``num_views``
    views of ``num_points`` points, every keypoint observing a point."""
    import pycolmap

    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig, o.num_points3D = 1, 1, num_views, num_points
    o.camera_width = o.camera_height = size_px
    if pinhole:
        o.camera_model_id = pycolmap.CameraModelId.PINHOLE
        o.camera_params = [focal_px, focal_px, size_px / 2, size_px / 2]
    else:
        o.camera_model_id = pycolmap.CameraModelId.SIMPLE_PINHOLE
        o.camera_params = [focal_px, size_px / 2, size_px / 2]
    o.num_points2D_without_point3D = 0
    o.sensor_from_rig_translation_stddev = o.sensor_from_rig_rotation_stddev = 0.0
    pycolmap.set_random_seed(0)
    return pycolmap.synthesize_dataset(o)
