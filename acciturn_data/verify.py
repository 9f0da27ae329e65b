"""Full integrity check of a release: every checksum, every member, every record.

:func:`verify_release` returns a list of problems, each naming the file (and member) at
fault; an empty list means the release is intact. Shard members are only hashed and, for
``.json``, parsed as JSON: nothing in a shard is ever unpickled or executed.
"""

from __future__ import annotations

import hashlib
import json
import os
import tarfile
from collections import Counter
from pathlib import Path
from typing import Dict, List, Tuple, Union

from .format import MANIFEST
from .loader import _MEMBER_SUFFIX, ReleaseError, open_release
from .schema import schema_errors
from .writer import sha256_file

_INDEX_FIELDS = ("key", "video_id", "frame_index", "split", "category", "R_sfm", "R_cali",
                 "azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg")


def _check_file(path: str, size: int, sha256: str) -> List[str]:
    if not os.path.isfile(path):
        return [f"{path}: missing (listed in {MANIFEST})"]
    actual_size = os.path.getsize(path)
    actual = sha256_file(Path(path))
    problems = []
    if actual_size != size:
        problems.append(f"{path}: size {actual_size} bytes, manifest says {size}")
    if actual != sha256:
        problems.append(f"{path}: sha256 {actual} does not match the manifest's {sha256}")
    return problems


def _shard_members(path: str) -> Tuple[Dict[str, Tuple[int, int]], List[str]]:
    """Members of a tar as name -> (data offset, size), and problems met while parsing."""
    members: Dict[str, Tuple[int, int]] = {}
    try:
        with tarfile.open(path, "r:") as tar:
            for info in tar:
                if info.isfile():
                    members[info.name] = (info.offset_data, info.size)
    except (tarfile.TarError, OSError, EOFError) as exc:
        return members, [f"{path}: unreadable tar ({exc})"]
    problems = []
    end = max((o + s for o, s in members.values()), default=0)
    if end > os.path.getsize(path):
        problems.append(f"{path}: truncated (members end at byte {end}, file has {os.path.getsize(path)})")
    return members, problems


def verify_release(source: Union[str, os.PathLike]) -> List[str]:
    """All problems found in the release at ``source`` (empty when it is intact)."""
    try:
        release = open_release(source)
    except ReleaseError as exc:
        return [str(exc)]
    problems: List[str] = []
    for entry in release.manifest["files"]:
        try:
            path = str(release.fetch(entry["path"]))
        except ReleaseError as exc:
            problems.append(str(exc))
            continue
        problems += _check_file(path, entry["size"], entry["sha256"])

    rows = release.index.to_pylist()
    by_shard: Dict[str, List[dict]] = {}
    for row in rows:
        by_shard.setdefault(row["shard"], []).append(row)
    shard_files = [e["path"] for e in release.manifest["files"] if e["role"] == "shard"]
    for shard in sorted(set(shard_files) | set(by_shard)):
        if shard not in shard_files:
            problems.append(f"index.parquet: rows point at {shard}, which the manifest does not list")
            continue
        path = str(release.fetch(shard))
        members, tar_problems = _shard_members(path)
        problems += tar_problems
        expected = set()
        with open(path, "rb") as f:
            for row in by_shard.get(shard, []):
                names = {m: f"{row['key']}.{suffix}" for m, suffix in _MEMBER_SUFFIX.items() if row[f"{m}_offset"] is not None}
                expected.update(names.values())
                missing = [n for n in names.values() if n not in members]
                if missing and not tar_problems:
                    problems.append(f"{path}: member {', '.join(missing)} is missing")
                f.seek(row["sample_offset"])
                span = f.read(row["sample_size"])
                if hashlib.sha256(span).hexdigest() != row["sample_sha256"]:
                    if not missing:
                        problems.append(f"{path}: sample {row['key']} ({', '.join(names.values())}) "
                                        "does not match its sha256 in index.parquet")
                    continue
                start = row["json_offset"] - row["sample_offset"]
                data = span[start: start + row["json_size"]]
                name = names["json"]
                try:
                    record = json.loads(data)
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    problems.append(f"{path}: member {name} is not JSON ({exc})")
                    continue
                errors = schema_errors("sample", record)
                if errors:
                    problems.append(f"{path}: member {name} violates the sample schema: " + "; ".join(errors))
                    continue
                diff = [k for k in _INDEX_FIELDS if record[k] != row[k]]
                if diff:
                    problems.append(f"{path}: member {name} disagrees with index.parquet on {diff}")
        for name in sorted(set(members) - expected):
            problems.append(f"{path}: unexpected member {name} (not in index.parquet; never decoded)")

    counts = Counter(row["video_id"] for row in rows)
    for video in release.videos.to_pylist():
        errors = schema_errors("video", video)
        if errors:
            problems.append(f"videos.parquet: clip {video['video_id']} violates the video schema: " + "; ".join(errors))
        if counts.get(video["video_id"], 0) != video["num_samples"]:
            problems.append(
                f"videos.parquet: clip {video['video_id']} says {video['num_samples']} samples, "
                f"index.parquet has {counts.get(video['video_id'], 0)}"
            )
    split_counts = Counter(row["split"] for row in rows)
    for split, info in release.manifest["splits"].items():
        if split_counts.get(split, 0) != info["samples"]:
            problems.append(f"{MANIFEST}: split {split} says {info['samples']} samples, index.parquet has {split_counts.get(split, 0)}")
    return problems
