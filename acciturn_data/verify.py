"""Full integrity check of a release: every checksum, every member, every record.

:func:`verify_release` returns a list of problems, each naming the file (and member) at
fault; an empty list means the release is intact. It goes on past a problem, so one run lists
all of them: every missing or altered file, files in the folder the manifest does not list,
index rows that are duplicated or point outside their shard, tar members that are not regular
files (links, devices, GNU or PAX sparse files) or whose names repeat (plain WebDataset readers
would serve a different copy), members the index does not know, records that break the schema
(or are JSON no reader should accept: nested too deeply, huge integers) or disagree with the
index (NaN agrees with NaN), index rotations that are not rotations, and crops or masks whose
image headers give another size than the record. Each sample's span is checked against both of
its checksums in the index: ``sample_sha256`` and, where the index has it (schema 1.3.0 on),
the fast ``sample_xxh3_128`` that the loader checks on every read. Shard members are only
hashed, parsed as JSON (``.json``) or read up to their image header (``.jpg``,
``.mask.png``; no pixel is decoded): nothing in a shard is ever unpickled or executed, and no byte range from the index
is read before it is checked. A folder that calls itself a download (``download.json``) is
checked for what it holds, not for what it says it holds
(:func:`~acciturn_data.release.download_holdings`).
"""

from __future__ import annotations

import io
import os
import tarfile
import warnings
from collections import Counter
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from .format import (INDEX, MANIFEST, MEMBER_SUFFIX, SAMPLE_SHA256, SAMPLE_XXH3_128, STAGING_FILES, VIDEOS,
                     UnsafePathError, check_rel_path, index_added_column_problems)
from .errors import ReleaseError
from .release import Release, download_holdings, index_faults, open_release
from .sources import LocalFiles
from .sample_fields import INDEX_MATRICES, matrix_column, rotation_faults, rotation_problem
from .schema import SchemaError, parse_record, record_errors, schema_errors
from .hashing import sha256_bytes, sha256_file, xxh3_128_bytes

_INDEX_FIELDS = ("key", "video_id", "frame_index", "split", "category", "R_sfm", "R_cali",
                 "azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg")


def _check_file(path: str, size: int, sha256: str) -> List[str]:
    actual_size = os.path.getsize(path)
    if actual_size != size:
        return [f"{path}: size {actual_size} bytes, manifest says {size}"]
    actual = sha256_file(Path(path))
    if actual != sha256:
        return [f"{path}: sha256 {actual} does not match the manifest's {sha256}"]
    return []


_REGULAR = (tarfile.REGTYPE, tarfile.AREGTYPE)
_KIND = {tarfile.GNUTYPE_SPARSE: "a GNU sparse file", tarfile.CONTTYPE: "a contiguous file",
         tarfile.SYMTYPE: "a symbolic link", tarfile.LNKTYPE: "a hard link", tarfile.CHRTYPE: "a character device",
         tarfile.BLKTYPE: "a block device", tarfile.FIFOTYPE: "a FIFO", tarfile.DIRTYPE: "a directory"}


def _shard_members(path: str) -> Tuple[Dict[str, List[Tuple[int, int]]], List[str]]:
    """Regular members of a tar as name -> [(data offset, size), ...] (several when a name
    repeats), and problems met while parsing: repeated names, members that are not regular files
    or whose names could leave a folder when extracted, truncation."""
    members: Dict[str, List[Tuple[int, int]]] = {}
    names: Counter = Counter()
    problems: List[str] = []
    try:
        with tarfile.open(path, "r:") as tar:
            for info in tar:
                names[info.name] += 1
                if info.type in _REGULAR and info.sparse is None:
                    members.setdefault(info.name, []).append((info.offset_data, info.size))
                    continue
                kind = "a sparse file (PAX GNU.sparse headers)" if info.type in _REGULAR else \
                    _KIND.get(info.type, f"of tar type {info.type!r}")
                link = f" to {info.linkname}" if info.issym() or info.islnk() else ""
                problems.append(f"{path}: member {info.name} is {kind}{link}, not a regular file")
    except (tarfile.TarError, OSError, EOFError) as exc:
        return members, problems + [f"{path}: unreadable tar ({exc})"]
    for name, n in sorted(names.items()):
        if n > 1:
            problems.append(f"{path}: member name {name} appears {n} times (a WebDataset reader would serve one of "
                            "them under that key)")
        try:
            check_rel_path(name, path)
        except UnsafePathError:
            problems.append(f"{path}: member name {name!r} is not a plain relative name (it could leave the folder "
                            "it is extracted to)")
    end = max((o + s for spans in members.values() for o, s in spans), default=0)
    if end > os.path.getsize(path):
        problems.append(f"{path}: truncated (members end at byte {end}, file has {os.path.getsize(path)})")
    return members, problems


def _unlisted_files(release: Release) -> List[str]:
    """Files in a local release folder that its manifest does not list (the metadata that
    ``acciturn publish`` stages next to a release is allowed at the top level)."""
    if not isinstance(release.files, LocalFiles):
        return []
    root = release.files.root
    listed = {e["path"] for e in release.manifest["files"]} | {MANIFEST, *STAGING_FILES}
    problems = []
    for folder, dirs, files in os.walk(root, followlinks=False):
        rel_dir = Path(folder).relative_to(root)
        entries = files + [d for d in dirs if (Path(folder) / d).is_symlink()]
        for name in sorted(entries):
            rel = (rel_dir / name).as_posix()
            if rel not in listed:
                problems.append(f"{root / rel}: in the release folder but not listed in {MANIFEST}")
    return sorted(problems)


def _check_rows(path: str, rows: List[dict], members: Dict[str, List[Tuple[int, int]]], tar_broken: bool) -> List[str]:
    """Every sample of one shard: its members exist where the index says, its span matches its
    sha256 and its xxh3-128 (where the row has one), its record is JSON, follows the sample
    schema and agrees with the index."""
    problems = []
    with open(path, "rb") as f:
        for row in rows:
            names = {m: f"{row['key']}.{suffix}" for m, suffix in MEMBER_SUFFIX.items() if row[f"{m}_offset"] is not None}
            missing = [n for n in names.values() if n not in members]
            if missing and not tar_broken:
                problems.append(f"{path}: member {', '.join(missing)} is missing")
            for m, name in names.items():
                spans = members.get(name, [])
                if spans and (row[f"{m}_offset"], row[f"{m}_size"]) not in spans:
                    o, s = spans[0]
                    problems.append(f"{path}: {INDEX} places member {name} at bytes {row[f'{m}_offset']}+{row[f'{m}_size']}, "
                                    f"the tar holds it at {o}+{s}")
            f.seek(row["sample_offset"])
            span = f.read(row["sample_size"])
            if sha256_bytes(span) != row[SAMPLE_SHA256]:
                if not missing:
                    problems.append(f"{path}: sample {row['key']} ({', '.join(names.values())}) "
                                    f"does not match its sha256 in {INDEX}")
                continue
            fast = row.get(SAMPLE_XXH3_128)
            if fast is not None and xxh3_128_bytes(span) != fast:
                problems.append(f"{path}: sample {row['key']} matches its sha256 but not its {SAMPLE_XXH3_128} "
                                f"{fast!r} in {INDEX} (the index's fast checksum is wrong)")
            start = row["json_offset"] - row["sample_offset"]
            name = names["json"]
            try:
                record = parse_record(span[start: start + row["json_size"]], f"{path}: member {name}")
            except SchemaError as exc:
                problems.append(str(exc))
                continue
            errors = record_errors("sample", record)
            if errors:
                problems.append(f"{path}: member {name} violates the sample schema: " + "; ".join(errors))
                continue
            diff = [k for k in _INDEX_FIELDS if not _same(record[k], row[k])]
            if diff:
                problems.append(f"{path}: member {name} disagrees with {INDEX} on {diff}")
                continue
            problems += _image_problems(path, row, span, names, record)
    return problems


def _same(a: Any, b: Any) -> bool:
    """A record's value equals the index's, NaN equal to NaN (numbers, matrices, text)."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True
    return a == b and isinstance(a, bool) == isinstance(b, bool)


def _image_problems(path: str, row: dict, span: bytes, names: Dict[str, str], record: dict) -> List[str]:
    """The crop and mask of one sample: a JPEG and a PNG whose headers give the size the record
    does (read from the headers alone: nothing is decoded, so a decompression bomb costs nothing)."""
    from PIL import Image, UnidentifiedImageError

    problems = []
    size = (record["image_width"], record["image_height"])
    for member, fmt in (("jpg", "JPEG"), ("mask", "PNG")):
        if member not in names:
            continue
        start = row[f"{member}_offset"] - row["sample_offset"]
        where = f"{path}: member {names[member]}"
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # reported below as a size
                with Image.open(io.BytesIO(span[start: start + row[f"{member}_size"]]), formats=(fmt,)) as image:
                    got = image.size
        except UnidentifiedImageError:
            problems.append(f"{where} is not a {fmt} image")
            continue
        except Image.DecompressionBombError as exc:
            problems.append(f"{where}: {exc}")
            continue
        except (OSError, SyntaxError, ValueError) as exc:
            problems.append(f"{where}: unreadable {fmt} header ({exc})")
            continue
        if got != size:
            problems.append(f"{where} is {got[0]}x{got[1]} pixels, the record says {size[0]}x{size[1]}")
    return problems


def _rotation_problems(index: Any, unreadable: Any, where: str) -> List[str]:
    """Index rotations (``R_sfm``, ``R_cali``) that are not rotations, naming each sample (up to
    five per column) and why."""
    problems = []
    keys, shards = index["key"].to_pylist(), index["shard"].to_pylist()
    for name in INDEX_MATRICES:
        try:
            values, valid = matrix_column(index[name])
        except ValueError as exc:
            problems.append(f"{where}: column {name} does not hold 3x3 numbers ({exc})")
            continue
        bad = np.flatnonzero(rotation_faults(values) & valid & ~unreadable)
        shown = [f"{keys[i]} of {shards[i]} ({rotation_problem(values[i])})" for i in bad[:5]]
        if len(bad):
            problems.append(f"{where}: {len(bad)} sample(s) have an {name} that is not a rotation: " + "; ".join(shown)
                            + (f" and {len(bad) - 5} more" if len(bad) > 5 else ""))
    return problems


def verify_release(source: Union[str, os.PathLike]) -> List[str]:
    """All problems found in the release at ``source`` (empty when it is intact)."""
    try:
        release = open_release(source, check_index=False)
    except ReleaseError as exc:
        return [str(exc)]
    problems: List[str] = []
    paths: Dict[str, Optional[str]] = {}
    held = download_holdings(release)  # a folder written by `acciturn download`: what it holds (None: everything)
    problems += held.problems if held is not None else []
    for entry in release.manifest["files"]:
        if held is not None and entry["path"] in held.absent:
            continue  # not downloaded and not in the folder (held.notes says so)
        try:
            path = str(release.fetch(entry["path"]))
        except ReleaseError as exc:
            problems.append(str(exc))
            paths[entry["path"]] = None
            continue
        paths[entry["path"]] = path
        if held is None or entry["path"] not in held.partial:  # a partial shard's samples are checked below
            problems += _check_file(path, entry["size"], entry["sha256"])
    problems += [p for p in _unlisted_files(release) if held is None or not held.owns(p)]

    where = f"{release.files.describe()}/{INDEX}"
    index_problems, unreadable = index_faults(release.index, release.manifest, where)
    problems += index_problems
    added = index_added_column_problems(release.index.schema, where)
    if added:
        problems += added
        unreadable = np.ones(release.index.num_rows, bool)
    if not unreadable.all():
        problems += _rotation_problems(release.index, unreadable, where)
    rows = release.index.to_pylist() if not unreadable.all() else []
    by_shard: Dict[str, List[dict]] = {}
    for row, bad in zip(rows, unreadable.tolist()):
        if not bad:
            by_shard.setdefault(row["shard"], []).append(row)
    shard_files = [e["path"] for e in release.manifest["files"] if e["role"] == "shard"]
    for shard in shard_files:
        path = paths.get(shard)
        if path is None:
            continue  # already reported as missing
        if held is not None and shard in held.partial:
            rows_held = [r for r in by_shard.get(shard, []) if r["key"] in held.partial[shard]]
            problems += _check_rows(path, rows_held, held.members(rows_held), False)  # members: the index's places
            continue
        members, tar_problems = _shard_members(path)
        problems += tar_problems
        shard_rows = by_shard.get(shard, [])
        problems += _check_rows(path, shard_rows, members, any("unreadable tar" in p for p in tar_problems))
        expected = {f"{row['key']}.{suffix}" for row in shard_rows for m, suffix in MEMBER_SUFFIX.items()
                    if row[f"{m}_offset"] is not None}
        for name in sorted(set(members) - expected):
            problems.append(f"{path}: unexpected member {name} (not in {INDEX}; never decoded)")

    counts = Counter(row["video_id"] for row in rows)
    for video in release.videos.to_pylist():
        errors = schema_errors("video", video)
        if errors:
            problems.append(f"{VIDEOS}: clip {video['video_id']} violates the video schema: " + "; ".join(errors))
        if counts.get(video["video_id"], 0) != video["num_samples"]:
            problems.append(
                f"{VIDEOS}: clip {video['video_id']} says {video['num_samples']} samples, "
                f"{INDEX} has {counts.get(video['video_id'], 0)}"
            )
    split_counts = Counter(row["split"] for row in rows)
    for split, info in release.manifest["splits"].items():
        if split_counts.get(split, 0) != info["samples"]:
            problems.append(f"{MANIFEST}: split {split} says {info['samples']} samples, {INDEX} has {split_counts.get(split, 0)}")
    return problems
