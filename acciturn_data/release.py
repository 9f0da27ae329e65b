"""Opening a release and selecting its samples: :func:`open_release` → :class:`Release`,
``Release.select(Selection(...))`` → rows of ``index.parquet``.

The manifest is checked against its schema and every path in it against the path rules of
:mod:`acciturn_data.format`; the index and video tables against their size and sha256 in the
manifest, and the index's byte ranges against the shards' sizes. Filters (:class:`Selection`)
are resolved on the index alone: no shard is read here.
"""

from __future__ import annotations

import json
import numbers
import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .errors import EmptySelectionWarning, NotCalibratedError, ReleaseError, SelectionError
from .format import (INDEX, INDEX_SCHEMA, MANIFEST, SPLITS, VIDEOS, UnsafePathError, check_rel_path,
                     index_added_column_problems)
from .hashing import sha256_bytes
from .schema import SchemaError, check_schema_version, validate
from .sources import LocalFiles, Source, resolve_files

__all__ = ["Release", "Selection", "open_release", "index_problems", "index_faults", "read_parquet_bytes",
           "manifest_path_problems", "max_table_bytes", "download_holdings", "unheld_problem"]


@dataclass(frozen=True)
class Selection:
    """Which samples to take from a release; the one set of filters that :func:`~acciturn_data.load`,
    :meth:`Release.select` and :func:`~acciturn_data.download` accept.

    ``split``: ``"train"``, ``"val"``, ``"test"``, a list of them, or ``None`` for all.
    ``max_cali_err``: degrees; keeps clips *calibrated* with ``cali_err_deg <= max_cali_err``
    (needs a calibrated release): a clip whose ``cali_err_deg`` is NaN or null is not calibrated
    and is never kept, whatever the bound (``inf`` included); ``max_cali_err=nan`` is refused
    with :class:`~acciturn_data.errors.SelectionError`. ``categories`` / ``video_ids``: keep only these (a single string is
    one value). ``None`` filters nothing.
    """

    split: Union[None, str, Sequence[str]] = "train"
    max_cali_err: Optional[float] = None
    categories: Optional[Sequence[str]] = None
    video_ids: Optional[Sequence[str]] = None

    def __post_init__(self) -> None:
        m = self.max_cali_err
        if m is not None:
            if isinstance(m, (bool, np.bool_)) or not isinstance(m, numbers.Real):
                raise SelectionError(f"max_cali_err must be a number of degrees or None, not {m!r}")
            if not isinstance(m, (int, float)):  # a numpy scalar: as a plain number
                object.__setattr__(self, "max_cali_err", float(m))
            if m != m:
                raise SelectionError("max_cali_err must be a number of degrees or None, not NaN (a NaN cali_err_deg "
                                     "means the clip is not calibrated, so no bound selects it)")

    def as_dict(self) -> Dict[str, Any]:
        return asdict(self)


@dataclass
class Release:
    """An opened release: its manifest, index and video tables, and access to its files."""

    files: Any
    manifest: Dict[str, Any]
    index: pa.Table
    videos: pa.Table
    manifest_raw: bytes = b""

    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def version(self) -> str:
        return self.manifest["version"]

    @property
    def calibrated(self) -> bool:
        return bool(self.manifest["calibrated"])

    def file_entry(self, rel: str) -> Dict[str, Any]:
        for entry in self.manifest["files"]:
            if entry["path"] == rel:
                return entry
        raise ReleaseError(f"{self.files.describe()}: {rel} is not listed in {MANIFEST}")

    def fetch(self, rel: str) -> Path:
        """Local path of release file ``rel`` (downloaded and checked first for remote sources)."""
        entry = self.file_entry(rel)
        return self.files.fetch(rel, entry["sha256"], entry["size"])

    def repair(self, rel: str) -> bool:
        """After a checksum failure in ``rel``: hash the cached copy of a remote file and, when it
        is corrupt, fetch it again (True); False when there is nothing to repair (local releases,
        or the cached copy is intact and the release itself is corrupt)."""
        repair = getattr(self.files, "repair", None)
        if repair is None:
            return False
        entry = self.file_entry(rel)
        return bool(repair(rel, entry["sha256"], entry["size"]))

    def __repr__(self) -> str:
        videos = self.videos.num_rows
        return (f"Release({self.name} {self.version}, {'calibrated' if self.calibrated else 'uncalibrated'}, "
                f"{self.index.num_rows} samples, {videos} clips, source={self.files.describe()!r})")

    def select(
        self,
        split: Union[None, str, Sequence[str], Selection] = "train",
        max_cali_err: Optional[float] = None,
        categories: Optional[Sequence[str]] = None,
        video_ids: Optional[Sequence[str]] = None,
    ) -> pa.Table:
        """Rows of the index passing the filters, in release order (shard, byte offset).

        The filters are a :class:`Selection` (``select(Selection(split="val"))``) or its
        fields as arguments (``select(split="val")``).

        ``max_cali_err`` keeps clips calibrated with ``cali_err_deg <= max_cali_err`` (degrees;
        a NaN error means not calibrated and is never kept) and needs a calibrated release (:class:`~acciturn_data.errors.NotCalibratedError` otherwise).
        A split, category or video id the release does not have raises
        :class:`~acciturn_data.errors.SelectionError` naming the values that exist; filters of
        existing values that together select no sample warn with
        :class:`~acciturn_data.errors.EmptySelectionWarning`, saying which filter emptied it.
        """
        if isinstance(split, Selection):
            if any(v is not None for v in (max_cali_err, categories, video_ids)):
                raise TypeError("select(): give either a Selection or filter arguments, not both")
            sel = split
        else:
            sel = Selection(split, max_cali_err, categories, video_ids)
        split, max_cali_err, categories, video_ids = sel.split, sel.max_cali_err, sel.categories, sel.video_ids
        table = self.index
        mask = pc.is_valid(table["key"])
        steps: List[Tuple[str, Any]] = []
        if split is not None:
            splits = [split] if isinstance(split, str) else list(split)
            bad = [s for s in splits if s not in SPLITS]
            if bad:
                raise SelectionError(f"unknown split(s) {bad}; splits are {list(SPLITS)}")
            mask = pc.and_(mask, pc.is_in(table["split"], pa.array(splits, pa.string())))
            steps.append((f"split={split!r}", mask))
        for name, values in (("categories", categories), ("video_ids", video_ids)):
            if values is None:
                continue
            if isinstance(values, str):
                values = [values]
            column = "category" if name == "categories" else "video_id"
            existing = sorted(set(self.videos[column].to_pylist()) | set(table[column].to_pylist()))
            unknown = [v for v in values if v not in existing]
            if unknown:
                shown = ", ".join(map(str, existing[:20])) + (f" and {len(existing) - 20} more" if len(existing) > 20 else "")
                raise SelectionError(f"{self.files.describe()}: {name}: {unknown} not in release {self.name} "
                                     f"{self.version}; it has {shown or 'none'}")
            mask = pc.and_(mask, pc.is_in(table[column], pa.array(list(values), pa.string())))
            steps.append((f"{name}={list(values)!r}", mask))
        if max_cali_err is not None:
            if not self.calibrated:
                err = NotCalibratedError(
                    f"{self.files.describe()}: release {self.name} {self.version} is not calibrated "
                    f"(manifest says calibrated: false), so max_cali_err={max_cali_err} cannot be "
                    "applied; calibrate it with the stage-1 model (`acciturn calibrate`) or pass "
                    "max_cali_err=None"
                )
                err.cli_message = (f"{self.files.describe()}: release {self.name} {self.version} is not calibrated, so "
                                   f"a calibration-error filter ({max_cali_err}) cannot be applied; calibrate it with "
                                   "`acciturn calibrate`, or drop the filter (leave out --max-cali-err; for acciturn "
                                   "train: --set max_cali_err=null)")
                raise err
            mask = pc.and_(mask, pc.less_equal(table["cali_err_deg"], float(max_cali_err)))
            steps.append((f"max_cali_err={max_cali_err}", mask))
        rows = table.filter(pc.fill_null(mask, False))
        if rows.num_rows == 0 and table.num_rows and steps:
            self._warn_empty(steps, max_cali_err, split)
        return rows

    def _warn_empty(self, steps: List[Tuple[str, Any]], max_cali_err: Optional[float], split: Any) -> None:
        """Warn which filter of ``steps`` (applied in order) left no sample, and what exists."""
        before, prev = self.index.num_rows, None
        for what, mask in steps:
            left = int(pc.sum(pc.fill_null(mask, False).cast(pa.int64())).as_py() or 0)
            if left == 0:
                detail = ""
                if what.startswith("max_cali_err"):
                    rows = self.index if prev is None else self.index.filter(pc.fill_null(prev, False))
                    errs = [e for e in rows["cali_err_deg"].to_pylist() if e is not None and e == e]
                    if errs:
                        detail = f"; their calibration errors range from {min(errs):.1f} to {max(errs):.1f} deg"
                elif what.startswith("split"):
                    counts = {s: int(pc.sum(pc.equal(self.index["split"], s).cast(pa.int64())).as_py() or 0) for s in SPLITS}
                    detail = "; samples per split: " + ", ".join(f"{s}={n}" for s, n in counts.items())
                else:
                    detail = f" (with {', '.join(w for w, _ in steps[:steps.index((what, mask))]) or 'no other filter'})"
                warnings.warn(f"{self.files.describe()}: {what} selects none of the {before} remaining sample(s) of "
                              f"{self.name} {self.version}{detail}", EmptySelectionWarning, stacklevel=4)
                return
            before, prev = left, mask


def download_holdings(release: Release) -> Any:
    """What a folder written by ``acciturn download`` holds
    (:class:`~acciturn_data.ranged.Holdings`), as far as the folder bears its
    ``download.json`` out; None for any other release, which holds every file it lists.

    The record is only a claim. A folder holding a listed file that is not a symbolic link was
    not written by ``acciturn download`` (its record is then a file the manifest does not list);
    a file the record calls absent but the folder holds counts as held whole; a shard it calls
    partial counts as partial only when the file is a partial shard, and then holds the samples
    the record names and those the partial shard's own ``held.json`` names."""
    root = getattr(release.files, "root", None)
    if root is None or not (Path(root) / INDEX).is_symlink():  # a download links every file it holds
        return None
    from .ranged import held_spans, view_holdings

    held = view_holdings(release)
    if held is None:
        return None
    root = Path(root)
    present = {e["path"] for e in release.manifest["files"] if os.path.lexists(root / e["path"])}
    if any(not (root / rel).is_symlink() for rel in present):
        return None
    held.absent = [rel for rel in held.absent if rel not in present]
    for rel in list(held.partial):
        spans = held_spans((root / rel).resolve()) if rel in present else None
        if spans is None:
            del held.partial[rel]  # not a partial shard: held whole (and checked as a whole file)
            if rel in present:
                held.whole.add(rel)
            else:
                held.absent.append(rel)
        else:
            held.partial[rel] |= {s.key for s in spans}
    return held


def unheld_problem(release: Release, rows: pa.Table, what: str) -> Optional[str]:
    """Why the download folder of ``release`` cannot serve the selected ``rows`` (``what``
    describes the selection), or None when it holds every one of them (always, for a release
    that is not a download folder)."""
    held = download_holdings(release)
    if held is None or rows.num_rows == 0:
        return None
    absent = set(held.absent)
    missing = [(shard, key) for shard, key in zip(rows["shard"].to_pylist(), rows["key"].to_pylist())
               if shard in absent or (shard in held.partial and key not in held.partial[shard])]
    if not missing:
        return None
    shard, key = missing[0]
    return (f"{release.files.describe()}: a partial download does not hold {len(missing)} of the {rows.num_rows} "
            f"sample(s) selected by {what} (e.g. {key} of {shard}); download them into this folder "
            "(acciturn download SOURCE ... --dest FOLDER) or select what it holds")


def max_table_bytes(files: Any = None) -> int:
    """Largest ``index.parquet`` / ``videos.parquet`` a release may have, in bytes: the
    ``max_index_bytes`` of the source's :class:`~acciturn_data.transfer.TransferConfig` (a local
    folder: one built from the environment, ``$ACCITURN_MAX_INDEX_BYTES``, default 1 GiB);
    checked against the manifest before reading."""
    config = getattr(files, "transfer", None)
    if config is None:
        from .transfer import TransferConfig

        config = TransferConfig()
    return int(config.max_index_bytes)


def read_parquet_bytes(data: bytes, where: str) -> pa.Table:
    """Parse a Parquet file held in memory, single-threaded.

    Parsing Python-owned bytes with Arrow's thread pool (``pq.read_table(pa.BufferReader(b))``
    with threads) lets a pool thread drop the last reference to the bytes after the call has
    returned; that needs the GIL, and a thread asking for the GIL while the interpreter is
    exiting is ended with ``pthread_exit``, whose unwinding through Arrow's ``noexcept`` frames
    calls ``std::terminate`` (exit 134, "terminate called without an active exception"). Read
    without threads, nothing outlives the call.
    """
    try:
        return pq.ParquetFile(pa.BufferReader(data)).read(use_threads=False)
    except (pa.ArrowException, OSError) as exc:
        raise ReleaseError(f"{where}: not a readable Parquet file ({exc})") from None


def manifest_path_problems(manifest: Dict[str, Any], where: str) -> List[str]:
    """Unsafe, duplicated or reserved paths in the manifest's ``files`` list (empty when all
    are fine); each problem names ``where`` and the path."""
    files = manifest.get("files")
    if not isinstance(files, list):
        return []
    problems: List[str] = []
    seen: Dict[str, int] = {}
    for i, entry in enumerate(files):
        rel = entry.get("path") if isinstance(entry, dict) else None
        try:
            check_rel_path(rel, f"{where}: files[{i}]")
        except UnsafePathError as exc:
            problems.append(str(exc))
            continue
        if rel == MANIFEST:
            problems.append(f"{where}: files[{i}] lists {MANIFEST} itself")
        if rel in seen:
            problems.append(f"{where}: files[{i}] repeats the path {rel!r} of files[{seen[rel]}]")
        seen.setdefault(rel, i)
    return problems


# index columns the loader reads, and the ones that may never be null
_INDEX_COLUMNS = ("key", "video_id", "frame_index", "split", "category", "shard", "sample_offset", "sample_size",
                  "sample_sha256", "jpg_offset", "jpg_size", "json_offset", "json_size", "mask_offset", "mask_size",
                  "R_sfm", "R_cali", "azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg")
_INDEX_NOT_NULL = ("key", "video_id", "frame_index", "split", "shard", "sample_offset", "sample_size", "sample_sha256",
                   "jpg_offset", "jpg_size", "json_offset", "json_size")


def _keys(index: pa.Table, bad: np.ndarray, limit: int = 5) -> str:
    keys = [index["key"][int(i)].as_py() for i in np.flatnonzero(bad)[:limit]]
    more = int(bad.sum()) - len(keys)
    return ", ".join(map(str, keys)) + (f" and {more} more" if more > 0 else "")


def index_problems(index: pa.Table, manifest: Dict[str, Any], where: str = INDEX) -> List[str]:
    """Rows of ``index`` a reader would trip on, one problem per kind naming up to five keys.

    Checked: the columns exist; no required cell is null; every key has one row; each row's
    shard is listed in the manifest as a shard; byte ranges are non-negative and inside the
    shard's size from the manifest; every member lies inside its sample's span.
    """
    return index_faults(index, manifest, where)[0]


def index_faults(index: pa.Table, manifest: Dict[str, Any], where: str = INDEX) -> Tuple[List[str], np.ndarray]:
    """:func:`index_problems`, and a boolean array marking the rows whose byte ranges must not be
    read (all rows when the table itself is unusable)."""
    missing = [c for c in _INDEX_COLUMNS if c not in index.column_names]
    if missing:
        return [f"{where}: missing column(s) {', '.join(missing)}"], np.ones(index.num_rows, bool)
    mistyped = [f"{c} is {index.schema.field(c).type}, the format says {INDEX_SCHEMA.field(c).type}"
                for c in _INDEX_COLUMNS if not index.schema.field(c).type.equals(INDEX_SCHEMA.field(c).type)]
    if mistyped:
        return [f"{where}: column type(s) differ from the format: " + "; ".join(mistyped)], np.ones(index.num_rows, bool)
    added = index_added_column_problems(index.schema, where)
    if added:
        return added, np.ones(index.num_rows, bool)
    problems = []
    nulls = [c for c in _INDEX_NOT_NULL if index[c].null_count]
    if nulls:
        return [f"{where}: null values in column(s) {', '.join(nulls)}"], np.ones(index.num_rows, bool)
    counts = pc.value_counts(index["key"]).to_pylist()
    dups = sorted(c["values"] for c in counts if c["counts"] > 1)
    if dups:
        problems.append(f"{where}: {len(dups)} key(s) have more than one row (e.g. {', '.join(dups[:5])}); "
                        "a sample must appear once")
    shard_sizes = {e["path"]: e["size"] for e in manifest["files"] if e.get("role") == "shard"}
    shards = index["shard"].to_pylist()
    unlisted = sorted(set(shards) - set(shard_sizes))
    if unlisted:
        problems.append(f"{where}: rows name shard(s) the manifest does not list as shards: "
                        + ", ".join(repr(s) for s in unlisted[:5]) + (f" and {len(unlisted) - 5} more" if len(unlisted) > 5 else ""))
    size = np.array([shard_sizes.get(s, -1) for s in shards], dtype=np.int64)
    col = {c: index[c].to_numpy(zero_copy_only=False) for c in ("sample_offset", "sample_size", "jpg_offset", "jpg_size",
                                                                 "json_offset", "json_size")}
    lo, n = col["sample_offset"].astype(np.int64), col["sample_size"].astype(np.int64)
    listed = size >= 0
    bad = listed & ((lo < 0) | (n <= 0) | (lo > size) | (n > size - np.maximum(lo, 0)))
    if bad.any():
        problems.append(f"{where}: {int(bad.sum())} row(s) have a sample byte range that is negative or beyond "
                        f"the shard's size in the manifest: {_keys(index, bad)}")
    ok = listed & ~bad
    hi = lo + n
    has_mask = pc.is_valid(index["mask_offset"]).to_numpy(zero_copy_only=False)
    half = has_mask != pc.is_valid(index["mask_size"]).to_numpy(zero_copy_only=False)
    if half.any():
        problems.append(f"{where}: {int(half.sum())} row(s) have only one of mask_offset and mask_size: {_keys(index, half)}")
    members = [("jpg", col["jpg_offset"], col["jpg_size"], ok), ("json", col["json_offset"], col["json_size"], ok),
               ("mask", pc.fill_null(index["mask_offset"], 0).to_numpy(zero_copy_only=False),
                pc.fill_null(index["mask_size"], 0).to_numpy(zero_copy_only=False), ok & has_mask & ~half)]
    unreadable = ~ok | half
    for name, off, length, checked in members:
        off, length = off.astype(np.int64), length.astype(np.int64)
        outside = checked & ((off < lo) | (off > hi) | (length < 0) | (length > hi - off))  # no int64 overflow
        if outside.any():
            problems.append(f"{where}: {int(outside.sum())} row(s) place their {name} member outside the sample's "
                            f"byte range: {_keys(index, outside)}")
        unreadable |= outside
    return problems, unreadable


def open_release(source: Source = None, version: Optional[str] = None, *, check_index: bool = True,
                 transfer: Optional["TransferConfig"] = None) -> Release:
    """Open a release from a directory or a remote source and check its manifest.

    The manifest must follow the manifest schema at the library's major version (every path in
    it relative and inside the release), and the index and video tables must match their size
    and sha256 in it. With ``check_index`` (the default) a release whose index has duplicated
    keys, byte ranges outside their shard or members outside their sample is refused (see
    :func:`index_problems`). ``version`` selects a version on a remote source (see
    :mod:`acciturn_data.remote`) and must match the manifest's. A local folder replaced while
    it is opened (``acciturn download`` swaps in an update) is opened again. ``transfer``
    (:class:`~acciturn_data.transfer.TransferConfig`) sets the network limits of a remote source.
    """
    files = resolve_files(source, version, transfer)
    for attempt in range(3):
        raw = files.manifest_bytes()
        try:
            return _open(files, raw, version, check_index)
        except ReleaseError:
            if attempt == 2 or not isinstance(files, LocalFiles) or files.manifest_bytes() == raw:
                raise
    raise AssertionError("unreachable")


def _open(files: Any, raw: bytes, version: Optional[str], check_index: bool) -> Release:
    where = f"{files.describe()}/{MANIFEST}"
    try:
        manifest = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ReleaseError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != "acciturn-data":
        raise ReleaseError(f"{where}: not an acciturn-data manifest")
    problems = manifest_path_problems(manifest, where)
    if problems:
        raise ReleaseError("; ".join(problems))
    try:
        check_schema_version(manifest.get("schema_version", "?"), where)
        validate("manifest", manifest, where)
    except SchemaError as exc:
        raise ReleaseError(str(exc)) from None
    if version is not None and manifest["version"] != version:
        raise ReleaseError(f"{where}: asked for version {version}, the release is version {manifest['version']}")
    release = Release(files, manifest, pa.table({}), pa.table({}), raw)
    tables = []
    for rel in (INDEX, VIDEOS):
        entry = release.file_entry(rel)
        limit = max_table_bytes(files)
        if entry["size"] > limit:
            raise ReleaseError(f"{where}: {rel} is {entry['size']} bytes, more than the limit of {limit} "
                               "(ACCITURN_MAX_INDEX_BYTES)")
        path = release.fetch(rel)
        actual_size = path.stat().st_size
        if actual_size != entry["size"]:
            raise ReleaseError(f"{path}: {actual_size} bytes, the manifest says {entry['size']}")
        data = path.read_bytes()
        if sha256_bytes(data) != entry["sha256"]:
            raise ReleaseError(
                f"{files.describe()}/{rel}: sha256 {sha256_bytes(data)} does not match the manifest's {entry['sha256']}"
            )
        tables.append(read_parquet_bytes(data, f"{files.describe()}/{rel}"))
    release.index, release.videos = tables
    if check_index:
        problems = index_problems(release.index, manifest, f"{files.describe()}/{INDEX}")
        if problems:
            raise ReleaseError("; ".join(problems))
    return release
