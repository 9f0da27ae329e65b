"""Writes a release directory (see :mod:`acciturn_data.format` for the layout).

Output is byte-for-byte deterministic for the same input: clips are ordered by
``(split, video_id)``, frames by ``frame_index``, tar members carry fixed metadata
(mtime 0, uid/gid 0, mode 0644, no user names), and the manifest is canonical JSON.
The release is assembled in ``<out>.partial`` and renamed into place after
``manifest.json`` is written, so a directory without a manifest is never a release.

Whether the output path may be written is decided by :mod:`acciturn_data.outputs`.
"""

from __future__ import annotations

import io
import json
import os
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from . import __version__, so3
from .atomic import canonical_json, write_atomic
from .hashing import sha256_bytes, sha256_file, xxh3_128_bytes
from .outputs import PARTIAL_MARKER, check_output, recover_release, remove_ours, replace_release
from .format import (INDEX, INDEX_SCHEMA, MANIFEST, MEMBER_SUFFIX, SPLITS, VIDEO_SCHEMA, VIDEOS, check_id, sample_key,
                     shard_name)
from .sample_fields import rotation_problem
from .schema import SCHEMA_VERSION, validate

@dataclass
class FrameSample:
    """One kept, registered frame of a clip.

    ``jpeg`` is the unmasked crop (JPEG bytes); ``mask_png`` an optional 8-bit mask of the crop
    (255 = object). ``R_sfm``/``R_gt`` are camera-from-object (OpenCV axes). ``K`` is the
    crop's 3×3 intrinsics in pixels; ``bbox_xyxy`` the crop box in source-frame pixels.
    """

    frame_index: int
    jpeg: bytes
    R_sfm: np.ndarray
    mask_png: Optional[bytes] = None
    R_gt: Optional[np.ndarray] = None
    K: Optional[np.ndarray] = None
    bbox_xyxy: Optional[Sequence[float]] = None


@dataclass
class VideoEntry:
    """One clip: its record fields and, when ``status == "ok"``, its frames.

    ``delta_R`` (3×3, right-multiplied: ``R_cali = R_sfm @ delta_R``) and ``cali_err_deg``
    are set on calibrated releases and left ``None`` otherwise.
    """

    video_id: str
    split: str
    category: str
    frames: List[FrameSample] = field(default_factory=list)
    status: str = "ok"
    failure_reason: Optional[str] = None
    source_url: Optional[str] = None
    license: Optional[str] = None
    num_source_frames: Optional[int] = None
    sfm_registered: Optional[int] = None
    sfm_num_points3d: Optional[int] = None
    sfm_mean_reproj_error_px: Optional[float] = None
    intrinsics_estimated: bool = False
    focal_source: Optional[str] = None
    focal_prior_px: Optional[float] = None
    focal_refined_px: Optional[float] = None
    qa_fov_deg: Optional[float] = None
    qa_step_half_ratio: Optional[float] = None
    qa_focal_perturb_turn_change: Optional[float] = None
    qa_given_focal_free_ratio: Optional[float] = None
    frames_unregistered: Optional[int] = None
    frames_inconsistent: Optional[int] = None
    qa_failed_check: Optional[str] = None
    qa_turn_span_deg: Optional[float] = None
    qa_turn_path_ratio: Optional[float] = None
    qa_fixed_focal_error_ratio: Optional[float] = None
    qa_fixed_focal_chi2: Optional[float] = None
    delta_R: Optional[np.ndarray] = None
    cali_err_deg: Optional[float] = None


def _matrix(x: Optional[np.ndarray]) -> Optional[List[List[float]]]:
    return None if x is None else np.asarray(x, dtype=np.float64).reshape(3, 3).tolist()


def _rotation(x: Any, what: str, tol: float = 1e-3) -> np.ndarray:
    """``x`` as a 3×3 float64 rotation, refusing NaN/inf, a reflection (det < 0) or a matrix
    further than ``tol`` from orthonormal (``max |RᵀR - I|``), with ``what`` in the message."""
    try:
        R = np.asarray(x, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        raise ValueError(f"{what} is not a 3x3 matrix") from None
    problem = rotation_problem(R, tol)
    if problem is not None:
        raise ValueError(f"{what} {problem}")
    return R


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = 0
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info


class _ShardSet:
    """Tar shards of one split, rolled over at clip boundaries once past the size target."""

    def __init__(self, root: Path, split: str, target_bytes: int) -> None:
        self.root, self.split, self.target = root, split, target_bytes
        self.number = -1
        self.tar: Optional[tarfile.TarFile] = None
        self.name = ""
        self.names: List[str] = []

    def start_video(self) -> None:
        if self.tar is None or self.tar.fileobj.tell() >= self.target:
            self.close()
            self.number += 1
            self.name = shard_name(self.split, self.number)
            (self.root / self.name).parent.mkdir(parents=True, exist_ok=True)
            self.tar = tarfile.open(self.root / self.name, "w", format=tarfile.GNU_FORMAT)
            self.names.append(self.name)

    def add(self, member: str, data: bytes) -> Dict[str, Any]:
        assert self.tar is not None
        info = _tarinfo(member, len(data))
        self.tar.addfile(info, io.BytesIO(data))
        # After addfile the stream sits at the end of the data padded to 512-byte blocks.
        offset = self.tar.offset - -(-len(data) // tarfile.BLOCKSIZE) * tarfile.BLOCKSIZE
        return {"offset": offset, "size": len(data)}

    def span_checksums(self, start: int, end: int) -> Tuple[str, str]:
        """sha256 and xxh3-128 (hex) of bytes [start, end) already written to the current shard."""
        assert self.tar is not None
        self.tar.fileobj.flush()
        with open(self.root / self.name, "rb") as f:
            f.seek(start)
            data = f.read(end - start)
        return sha256_bytes(data), xxh3_128_bytes(data)

    def close(self) -> None:
        if self.tar is not None:
            self.tar.close()
            self.tar = None


def _sample_record(video: VideoEntry, frame: FrameSample) -> Dict[str, Any]:
    with Image.open(io.BytesIO(frame.jpeg)) as im:
        if im.format != "JPEG":
            raise ValueError(f"clip {video.video_id} frame {frame.frame_index}: crop is {im.format}, not JPEG")
        width, height = im.size
    where = f"clip {video.video_id} frame {frame.frame_index}"
    R_sfm = so3.project_to_so3(_rotation(frame.R_sfm, f"{where}: R_sfm"))
    R_cali = euler = None
    if video.delta_R is not None:
        R_cali = R_sfm @ so3.project_to_so3(_rotation(video.delta_R, f"clip {video.video_id}: delta_R"))
        euler = [float(v) for v in so3.matrix_to_euler(R_cali, degrees=True)]
    return {
        "schema_version": SCHEMA_VERSION,
        "key": sample_key(video.video_id, frame.frame_index),
        "video_id": video.video_id,
        "frame_index": int(frame.frame_index),
        "split": video.split,
        "category": video.category,
        "R_sfm": _matrix(R_sfm),
        "R_cali": _matrix(R_cali),
        "azimuth_deg": None if euler is None else euler[0],
        "elevation_deg": None if euler is None else euler[1],
        "inplane_deg": None if euler is None else euler[2],
        "cali_err_deg": None if video.cali_err_deg is None else float(video.cali_err_deg),
        "R_gt": _matrix(frame.R_gt),
        "K": _matrix(frame.K),
        "bbox_xyxy": None if frame.bbox_xyxy is None else [float(v) for v in frame.bbox_xyxy],
        "image_width": width,
        "image_height": height,
        "has_mask": frame.mask_png is not None,
    }


def _finite_or_none(x: Optional[float]) -> Optional[float]:
    return None if x is None or not np.isfinite(x) else float(x)


def _video_record(video: VideoEntry) -> Dict[str, Any]:
    ok = video.status == "ok"
    return {
        "video_id": video.video_id,
        "split": video.split,
        "category": video.category,
        "status": video.status,
        "failure_reason": video.failure_reason,
        "source_url": video.source_url,
        "license": video.license,
        "num_source_frames": int(video.num_source_frames if video.num_source_frames is not None else len(video.frames)),
        "num_samples": len(video.frames) if ok else 0,
        "sfm_registered": video.sfm_registered,
        "sfm_num_points3d": video.sfm_num_points3d,
        "sfm_mean_reproj_error_px": video.sfm_mean_reproj_error_px,
        "intrinsics_estimated": bool(video.intrinsics_estimated),
        "focal_source": video.focal_source,
        "focal_prior_px": _finite_or_none(video.focal_prior_px),
        "focal_refined_px": _finite_or_none(video.focal_refined_px),
        "focal_ratio": (_finite_or_none(video.focal_refined_px / video.focal_prior_px)
                        if video.focal_refined_px and video.focal_prior_px else None),
        "qa_fov_deg": _finite_or_none(video.qa_fov_deg),
        "qa_step_half_ratio": _finite_or_none(video.qa_step_half_ratio),
        "qa_focal_perturb_turn_change": _finite_or_none(video.qa_focal_perturb_turn_change),
        "qa_given_focal_free_ratio": _finite_or_none(video.qa_given_focal_free_ratio),
        "frames_unregistered": None if video.frames_unregistered is None else int(video.frames_unregistered),
        "frames_inconsistent": None if video.frames_inconsistent is None else int(video.frames_inconsistent),
        "qa_failed_check": video.qa_failed_check,
        "qa_turn_span_deg": _finite_or_none(video.qa_turn_span_deg),
        "qa_turn_path_ratio": _finite_or_none(video.qa_turn_path_ratio),
        "qa_fixed_focal_error_ratio": _finite_or_none(video.qa_fixed_focal_error_ratio),
        "qa_fixed_focal_chi2": _finite_or_none(video.qa_fixed_focal_chi2),
        "cali_err_deg": None if video.cali_err_deg is None else float(video.cali_err_deg),
        "delta_R": _matrix(video.delta_R),
    }


def _checked_entries(videos: Iterable[VideoEntry]) -> Tuple[List[VideoEntry], bool]:
    """The clips in release order ``(split, video_id)`` after checking ids, splits and that
    calibration is all or nothing; and whether the release is calibrated."""
    entries = sorted(videos, key=lambda v: (SPLITS.index(v.split) if v.split in SPLITS else 99, v.video_id))
    seen = set()
    for v in entries:
        check_id(v.video_id)
        if v.split not in SPLITS:
            raise ValueError(f"clip {v.video_id}: split {v.split!r} is not one of {SPLITS}")
        if v.video_id in seen:
            raise ValueError(f"clip {v.video_id}: appears twice")
        seen.add(v.video_id)
    ok = [v for v in entries if v.status == "ok"]
    cal_flags = {(v.delta_R is not None) and (v.cali_err_deg is not None) for v in ok}
    if len(cal_flags) > 1:
        raise ValueError("some clips carry calibration (delta_R, cali_err_deg) and others do not")
    return entries, cal_flags == {True}


def _write_sample(shards: _ShardSet, video: VideoEntry, frame: FrameSample) -> Dict[str, Any]:
    """Append one frame's members to the split's shards; return its ``index.parquet`` row."""
    record = _sample_record(video, frame)
    key = record["key"]
    validate("sample", record, f"clip {video.video_id} frame {frame.frame_index}")
    loc = {"jpg": shards.add(f"{key}.{MEMBER_SUFFIX['jpg']}", frame.jpeg)}
    loc["json"] = shards.add(f"{key}.{MEMBER_SUFFIX['json']}", canonical_json(record))
    if frame.mask_png is not None:
        loc["mask"] = shards.add(f"{key}.{MEMBER_SUFFIX['mask']}", frame.mask_png)
    row = {k: record[k] for k in ("key", "video_id", "frame_index", "split", "category")}
    row["shard"] = shards.name
    start = loc["jpg"]["offset"]
    last = loc.get("mask", loc["json"])
    row["sample_offset"], row["sample_size"] = start, last["offset"] + last["size"] - start
    row["sample_sha256"], row["sample_xxh3_128"] = shards.span_checksums(start, start + row["sample_size"])
    for member in MEMBER_SUFFIX:
        m = loc.get(member)
        row[f"{member}_offset"] = None if m is None else m["offset"]
        row[f"{member}_size"] = None if m is None else m["size"]
    for col in ("R_sfm", "R_cali", "azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg"):
        row[col] = record[col]
    return row


def _write_shards(tmp: Path, entries: List[VideoEntry], shard_sets: Dict[str, _ShardSet], shard_target_bytes: int
                  ) -> Tuple[List[Dict[str, Any]], List[Dict[str, Any]], Dict[str, Dict[str, int]]]:
    """Every ok clip's frames into its split's shards (``shard_sets`` is filled as shards open,
    so the caller can close them on failure). Returns the index rows, the video rows (all
    clips) and per split the counts of clips, samples and shards."""
    rows: List[Dict[str, Any]] = []
    video_rows: List[Dict[str, Any]] = []
    split_counts: Dict[str, Dict[str, int]] = {}
    for v in entries:
        vrec = _video_record(v)
        validate("video", vrec, f"clip {v.video_id}")
        video_rows.append(vrec)
        if v.status != "ok":
            continue
        if not v.frames:
            raise ValueError(f"clip {v.video_id}: status ok but no frames")
        shards = shard_sets.setdefault(v.split, _ShardSet(tmp, v.split, shard_target_bytes))
        shards.start_video()
        counts = split_counts.setdefault(v.split, {"videos": 0, "samples": 0, "shards": 0})
        counts["videos"] += 1
        frames = sorted(v.frames, key=lambda f: f.frame_index)
        if len({f.frame_index for f in frames}) != len(frames):
            raise ValueError(f"clip {v.video_id}: duplicate frame_index")
        for frame in frames:
            rows.append(_write_sample(shards, v, frame))
            counts["samples"] += 1
    for split, shards in shard_sets.items():
        shards.close()
        split_counts[split]["shards"] = len(shards.names)
    return rows, video_rows, split_counts


def _file_entries(tmp: Path) -> List[Dict[str, Any]]:
    """The manifest's ``files``: every file written so far, with size, sha256 and role."""
    files = []
    for path in sorted(p for p in tmp.rglob("*") if p.is_file() and p.name != PARTIAL_MARKER):
        rel = path.relative_to(tmp).as_posix()
        role = "shard" if rel.endswith(".tar") else {INDEX: "index", VIDEOS: "videos"}.get(rel, "other")
        files.append({"path": rel, "size": path.stat().st_size, "sha256": sha256_file(path), "role": role})
    return files


def write_release(
    out_dir: os.PathLike,
    videos: Iterable[VideoEntry],
    name: str,
    version: str,
    build_config: Dict[str, Any],
    *,
    license: Optional[str] = None,
    shard_target_bytes: int = 256 * 1024 * 1024,
    stage1_checkpoint_sha256: Optional[str] = None,
    parent: Optional[Dict[str, str]] = None,
    overwrite: bool = False,
) -> Path:
    """Write a release to ``out_dir`` and return its path.

    ``videos`` may be any iterable (frames are consumed one clip at a time, but clips are
    sorted first, so all entries are held in memory). A clip with ``status != "ok"`` is
    recorded in ``videos.parquet`` with its reason and contributes no samples. Either every
    ok clip carries ``delta_R``/``cali_err_deg`` (a calibrated release) or none does. Every
    ``R_sfm`` (and ``delta_R``) must be a finite rotation: NaN and reflections are refused,
    naming the clip and frame.

    ``out_dir`` must not exist, be empty, or (with ``overwrite=True``) hold a release this
    library wrote with no file its manifest does not list (:func:`check_output`); anything else
    raises :class:`OutputError`. A replaced release is swapped atomically where the OS allows it
    (:func:`replace_release`).

    Steps: check the clips → shards → the two tables → the manifest (last) in
    ``<out>.partial`` → swap into ``out``.
    """
    out = Path(out_dir)
    recover_release(out)
    check_output(out, "release", overwrite=overwrite)
    tmp = out.with_name(out.name + ".partial")
    check_output(tmp, "partial", overwrite=True)
    entries, calibrated = _checked_entries(videos)
    if tmp.exists():
        remove_ours(tmp)
    tmp.mkdir(parents=True)
    (tmp / PARTIAL_MARKER).touch()
    shard_sets: Dict[str, _ShardSet] = {}
    try:
        rows, video_rows, split_counts = _write_shards(tmp, entries, shard_sets, shard_target_bytes)
        # zstd, not pyarrow's default snappy: every open reads the index whole (its sha256 is
        # checked), and its hex checksums, a third of it, shrink by half only under an entropy coder
        pq.write_table(pa.Table.from_pylist(rows, schema=INDEX_SCHEMA), tmp / INDEX, compression="zstd")
        pq.write_table(pa.Table.from_pylist(video_rows, schema=VIDEO_SCHEMA), tmp / VIDEOS, compression="zstd")
        manifest = {
            "format": "acciturn-data",
            "name": name,
            "version": version,
            "schema_version": SCHEMA_VERSION,
            "library_version": __version__,
            "calibrated": calibrated,
            "stage1_checkpoint_sha256": stage1_checkpoint_sha256,
            "parent": parent,
            "categories": sorted({v.category for v in entries if v.status == "ok"}),
            "splits": {s: split_counts[s] for s in SPLITS if s in split_counts},
            "files": _file_entries(tmp),
            "build": {"config": build_config, "config_sha256": sha256_bytes(canonical_json(build_config))},
            "license": license,
        }
        validate("manifest", manifest, f"{out / MANIFEST}")
        write_atomic(tmp / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    except BaseException:
        for shards in shard_sets.values():
            shards.close()
        remove_ours(tmp)
        raise
    return replace_release(tmp, out)
