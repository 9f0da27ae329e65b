"""The clip's COLMAP database: its one camera, keypoint edits, match bookkeeping."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np

from ..intrinsics import SourceCamera
from .frames import WorkCamera
from .job import CropToSource


@contextmanager
def open_database(db_path: Path) -> Iterator[Any]:
    """The clip's COLMAP database, open for the ``with`` block and closed after it."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        yield db
    finally:
        db.close()


def fresh_database(work: Path) -> Path:
    """``<work>/database.db``, with any earlier database (and its SQLite side files) removed."""
    work.mkdir(parents=True, exist_ok=True)
    db_path = work / "database.db"
    for p in [db_path, work / "database.db-shm", work / "database.db-wal"]:
        p.unlink(missing_ok=True)
    return db_path


def camera_model(camera: SourceCamera) -> Tuple[str, List[float]]:
    """COLMAP model name and parameters (in the camera's own frame): PINHOLE for a given camera,
    else SIMPLE_PINHOLE (SIMPLE_RADIAL with ``distortion``) at the focal prior."""
    cx, cy = camera.principal_point
    if camera.given:
        return "PINHOLE", [camera.fx, camera.fy, cx, cy]
    if camera.distortion:
        return "SIMPLE_RADIAL", [camera.focal_prior_px, cx, cy, 0.0]
    return "SIMPLE_PINHOLE", [camera.focal_prior_px, cx, cy]


def colmap_camera(camera: WorkCamera, focal_px: Optional[float] = None):
    """A ``pycolmap.Camera`` for ``camera``, starting from ``focal_px`` when it is unknown."""
    import pycolmap

    model, params = camera_model(camera)
    if focal_px is not None and not camera.given:
        params[0] = focal_px
    cam = pycolmap.Camera(model=model, width=camera.width, height=camera.height, params=params)
    cam.has_prior_focal_length = camera.given
    return cam


def set_focal(db_path: Path, camera: WorkCamera, focal_px: float) -> None:
    """Reset the clip's camera in the database to start mapping from ``focal_px``."""
    with open_database(db_path) as db:
        (cam,) = db.read_all_cameras()
        fresh = colmap_camera(camera, focal_px)
        cam.model, cam.width, cam.height, cam.params = fresh.model, fresh.width, fresh.height, fresh.params
        cam.has_prior_focal_length = fresh.has_prior_focal_length
        db.update_camera(cam)


def keypoints_to_work(db_path: Path, to_work: Optional[Dict[str, CropToSource]]) -> None:
    """Map every image's keypoints (and SIFT affine shapes) from crop to work-frame pixels."""
    if not to_work:
        return
    with open_database(db_path) as db:
        for image in db.read_all_images():
            s, x0, y0 = to_work[image.name]
            kp = np.array(db.read_keypoints(image.image_id), dtype=np.float64)
            if not len(kp):
                continue
            kp[:, 0] = kp[:, 0] / s + x0
            kp[:, 1] = kp[:, 1] / s + y0
            kp[:, 2:] /= s  # affine shape (a11, a12, a21, a22) or scale/orientation columns scale alike
            if kp.shape[1] == 4:  # (x, y, scale, orientation): the orientation does not scale
                kp[:, 3] *= s
            db.update_keypoints(image.image_id, kp.astype(np.float32))


def clear_matches(db_path: Path) -> None:
    with open_database(db_path) as db:
        db.clear_matches()
        db.clear_two_view_geometries()


def verified_pairs(db_path: Path) -> int:
    """Pairs with at least 15 geometrically verified inliers (``num_verified_image_pairs`` counts all)."""
    with open_database(db_path) as db:
        _, geoms = db.read_two_view_geometries()
        return sum(1 for g in geoms if len(g.inlier_matches) >= 15)


def largest_linked_set(db_path: Path) -> int:
    """Frames in the largest set linked by pairs with at least one verified inlier match. No
    model of these matches registers more: a frame registers only through correspondences to
    frames already in the model."""
    import pycolmap

    with open_database(db_path) as db:
        images = [image.image_id for image in db.read_all_images()]
        pair_ids, geoms = db.read_two_view_geometries()
    parent = {i: i for i in images}

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for pair_id, geom in zip(pair_ids, geoms):
        if len(geom.inlier_matches):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            parent[root(a)] = root(b)
    sizes: Dict[int, int] = {}
    for i in images:
        sizes[root(i)] = sizes.get(root(i), 0) + 1
    return max(sizes.values(), default=0)


def copy_database(db_path: Path, dest: Path) -> Path:
    """A consistent copy of the database at ``dest`` (SQLite's backup, side files included)."""
    import sqlite3

    dest.unlink(missing_ok=True)
    src, dst = sqlite3.connect(str(db_path)), sqlite3.connect(str(dest))
    try:
        src.backup(dst)
    finally:
        dst.close()
        src.close()
    return dest
