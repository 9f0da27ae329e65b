"""The release contract in one place: file names, shard member names, sample keys, the
columns of the two parquet tables, and the rules for paths a release names.

A release is a directory holding::

    manifest.json            written last; without it the directory is not a release
    index.parquet            one row per sample (see docs/schema.md)
    videos.parquet           one row per clip, including failed and rejected clips
    shards/<split>-NNNNNN.tar WebDataset shards: <key>.jpg, <key>.json, optional <key>.mask.png

The JSON records inside the shards and the video rows follow the versioned JSON Schemas in
``acciturn_data/schemas`` (:mod:`acciturn_data.schema`); the parquet columns are
:data:`INDEX_SCHEMA` and :data:`VIDEO_SCHEMA` below (docs/schema.md documents both; a test
checks that the docs and these agree). Shards hold one split each, every clip's frames are contiguous, and a clip never spans
shards unless it alone exceeds the shard size target.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import List, Optional

import pyarrow as pa

from .errors import AcciturnError

MANIFEST = "manifest.json"
INDEX = "index.parquet"
VIDEOS = "videos.parquet"
SHARD_DIR = "shards"
SPLITS = ("train", "val", "test")
# a sample's members: index column prefix -> tar member suffix (``<key>.<suffix>``), in the
# order they are written; ``mask`` is optional
MEMBER_SUFFIX = {"jpg": "jpg", "json": "json", "mask": "mask.png"}
MEMBERS = tuple(MEMBER_SUFFIX.values())
# files a publish staging folder holds besides the release's own
STAGING_FILES = ("README.md", "croissant.json", "CITATION.cff")
_ID = re.compile(r"^[A-Za-z0-9_-]{1,80}$")


# a 3×3 rotation, row-major, float64
MATRIX = pa.list_(pa.list_(pa.float64(), 3), 3)
# ``index.parquet``: one row per sample, sorted by (split, video_id, frame_index)
INDEX_SCHEMA = pa.schema(
    [
        ("key", pa.string()),
        ("video_id", pa.string()),
        ("frame_index", pa.int64()),
        ("split", pa.string()),
        ("category", pa.string()),
        ("shard", pa.string()),
        ("sample_offset", pa.int64()),
        ("sample_size", pa.int64()),
        ("sample_sha256", pa.string()),
        ("sample_xxh3_128", pa.string()),
        ("jpg_offset", pa.int64()),
        ("jpg_size", pa.int64()),
        ("json_offset", pa.int64()),
        ("json_size", pa.int64()),
        ("mask_offset", pa.int64()),
        ("mask_size", pa.int64()),
        ("R_sfm", MATRIX),
        ("R_cali", MATRIX),
        ("azimuth_deg", pa.float64()),
        ("elevation_deg", pa.float64()),
        ("inplane_deg", pa.float64()),
        ("cali_err_deg", pa.float64()),
    ]
)

# index columns added in a later minor schema version (column -> the version): an index written
# before lacks them, and a reader treats a missing one as a column of nulls
INDEX_ADDED_COLUMNS = {"sample_xxh3_128": "1.3.0"}
# the index's per-sample checksums: sha256 (always there) and the fast xxh3-128 (since 1.3.0)
SAMPLE_SHA256 = "sample_sha256"
SAMPLE_XXH3_128 = "sample_xxh3_128"
# index columns that say where a sample's bytes lie and what they hash to (storage, not the
# sample's fields): the shard, the span's and members' offsets and sizes, the checksums
INDEX_STORAGE_COLUMNS = ("shard", "sample_offset", "sample_size", SAMPLE_SHA256, SAMPLE_XXH3_128,
                         *(f"{member}_{what}" for member in MEMBER_SUFFIX for what in ("offset", "size")))


def index_added_column_problems(schema: pa.Schema, where: str) -> List[str]:
    """Problems with the columns of :data:`INDEX_ADDED_COLUMNS` that an index has: each one
    present must have the type :data:`INDEX_SCHEMA` gives it (``where`` names the file)."""
    return [f"{where}: column {name} is {schema.field(name).type}, the format says {INDEX_SCHEMA.field(name).type}"
            for name in INDEX_ADDED_COLUMNS
            if name in schema.names and not schema.field(name).type.equals(INDEX_SCHEMA.field(name).type)]


# ``videos.parquet``: one row per clip, failed and rejected clips included
VIDEO_SCHEMA = pa.schema(
    [
        ("video_id", pa.string()),
        ("split", pa.string()),
        ("category", pa.string()),
        ("status", pa.string()),
        ("failure_reason", pa.string()),
        ("source_url", pa.string()),
        ("license", pa.string()),
        ("num_source_frames", pa.int64()),
        ("num_samples", pa.int64()),
        ("sfm_registered", pa.int64()),
        ("sfm_num_points3d", pa.int64()),
        ("sfm_mean_reproj_error_px", pa.float64()),
        ("intrinsics_estimated", pa.bool_()),
        ("focal_source", pa.string()),
        ("focal_prior_px", pa.float64()),
        ("focal_refined_px", pa.float64()),
        ("focal_ratio", pa.float64()),
        ("qa_fov_deg", pa.float64()),
        ("qa_step_half_ratio", pa.float64()),
        ("qa_focal_perturb_turn_change", pa.float64()),
        ("qa_given_focal_free_ratio", pa.float64()),
        ("frames_unregistered", pa.int64()),
        ("frames_inconsistent", pa.int64()),
        ("qa_failed_check", pa.string()),
        ("qa_turn_span_deg", pa.float64()),
        ("qa_turn_path_ratio", pa.float64()),
        ("qa_fixed_focal_error_ratio", pa.float64()),
        ("qa_fixed_focal_chi2", pa.float64()),
        ("cali_err_deg", pa.float64()),
        ("delta_R", MATRIX),
    ]
)


def check_id(video_id: str) -> str:
    """Return ``video_id`` if it is usable in a sample key (letters, digits, ``_``, ``-``)."""
    if not isinstance(video_id, str) or not _ID.match(video_id):
        raise ValueError(
            f"invalid video id {video_id!r}: use 1-80 letters, digits, '_' or '-' (no dots, "
            "which WebDataset reads as member separators)"
        )
    return video_id


def sample_key(video_id: str, frame_index: int) -> str:
    """``<video_id>__<frame_index:06d>``: unique per frame and free of dots."""
    return f"{check_id(video_id)}__{int(frame_index):06d}"


def shard_name(split: str, number: int) -> str:
    """Relative path of shard ``number`` of ``split``."""
    return f"{SHARD_DIR}/{split}-{number:06d}.tar"


# -- paths named by a release or a mirror ----------------------------------------------------
# Every path a manifest or an index names is relative to the release root, in POSIX form, and
# made of parts that start with a letter, digit or '_' followed by letters, digits, '_', '-'
# or '.': no absolute paths, no '.'/'..' parts, no empty parts, no backslashes, no drive
# letters or other ':' forms, no hidden names. The manifest schema carries the same pattern.
REL_PATH_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9._-]{0,254}(/[A-Za-z0-9_][A-Za-z0-9._-]{0,254}){0,15}$"
_REL_PATH = re.compile(REL_PATH_PATTERN)


class UnsafePathError(AcciturnError, ValueError):
    """A path from a release or a mirror that could leave the release folder."""


def check_rel_path(rel: object, where: str) -> str:
    """Return ``rel`` if it is a safe release-relative path (see :data:`REL_PATH_PATTERN`);
    otherwise raise :class:`UnsafePathError` naming ``where`` and the path."""
    if not isinstance(rel, str) or not _REL_PATH.fullmatch(rel):  # fullmatch: no final newline either
        why = "not a string" if not isinstance(rel, str) else (
            "absolute" if rel.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", rel) else
            "has a '..' or '.' part" if any(p in (".", "..") for p in re.split(r"[/\\]", rel)) else
            "has a backslash" if "\\" in rel else
            "not a plain relative path (parts are letters, digits, '_', '-', '.', not starting with '.' or '-')")
        raise UnsafePathError(f"{where}: unsafe path {rel!r} ({why}); release paths stay inside the release folder")
    return rel


def is_within(path: Path, root: Path) -> bool:
    """``path`` is ``root`` or lies below it (compares the paths as given; resolve them first)."""
    return path == root or root in path.parents


def join_inside(root: "str | os.PathLike", rel: str, where: str, *, target_name: Optional[str] = None) -> Path:
    """``root / rel`` after checking that it cannot reach outside ``root``.

    ``rel`` must pass :func:`check_rel_path`, and no directory between ``root`` and the file may
    be a symbolic link leading out of ``root`` (the existing part of the path is resolved). The
    file itself may be a symbolic link only into ``root`` or, when ``target_name`` is given, to
    a file of that name (the content-addressed blobs a download links to are named by their
    sha256). The path need not exist. Raises :class:`UnsafePathError` naming ``where``.
    """
    check_rel_path(rel, where)
    base = Path(root)
    real_root = base.resolve()
    path = base.joinpath(*rel.split("/"))
    parent = path.parent
    while not parent.exists() and parent != base:  # the deepest existing folder on the way
        parent = parent.parent
    if not is_within(parent.resolve(), real_root):
        raise UnsafePathError(f"{where}: path {rel!r} leads out of {base} through a symbolic link "
                              f"({parent} -> {parent.resolve()})")
    if path.is_symlink():
        real = path.resolve()
        if not (is_within(real, real_root) or (target_name is not None and real.name == target_name)):
            raise UnsafePathError(f"{where}: {path} is a symbolic link to {real}, outside {base}")
    return path
