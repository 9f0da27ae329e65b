"""Partial shards: only the selected samples of a remote shard, fetched with HTTP Range requests.

A selection over a remote release names, per shard, the byte spans of its samples
(``sample_offset``, ``sample_size`` and ``sample_sha256`` in ``index.parquet``). Those spans are
sorted and coalesced into *runs*: neighbouring spans whose gap is at most ``range_gap``
bytes (default 1 MiB) are fetched by one request, and no run grows past ``range_max``
bytes (default 16 MiB; a single larger sample is one run). Up to ``range_connections``
runs (default 4) are in flight at once. When the runs would cover at least
``range_whole`` (default 0.5) of a shard's bytes the whole shard is fetched instead. These are
fields of :class:`~acciturn_data.transfer.TransferConfig` (``ACCITURN_RANGE_GAP``,
``ACCITURN_RANGE_MAX``, ``ACCITURN_RANGE_CONNECTIONS``, ``ACCITURN_RANGE_WHOLE``); every function
here that needs one takes ``config`` (None: a config built from the environment at the call).

Each sample is hashed as its bytes arrive and written only when it matches its
``sample_sha256``; a run that brings a wrong sample is rejected from that sample on and fetched
again (once more from the same mirror, then from the next). A cut transfer resumes at the first
sample not yet verified, within the same call or a later one; a failed fetch that verified no
sample keeps no partial file. Shards listed beyond ``max_file_bytes`` are refused
before any file is made.

A *partial shard* is a sparse file of the shard's full size in which only the verified samples'
bytes are written, each at the same offset as in the shard; everything else is a hole that reads
as zeros (tar headers included, so a tar reader sees an empty archive, never unverified bytes).
The loader therefore reads it by the index's offsets like a whole shard. Cache layout (under
``TransferConfig.cache_dir``)::

    ranged/<shard sha256>/<set key>/<shard sha256>   the sparse file (named like the shard's blob)
    ranged/<shard sha256>/<set key>/held.json        which samples it holds
    partial/ranged-<shard sha256>-<set key>          a partial shard still being fetched

``<set key>`` is the first 32 hex digits of the sha256 over the shard's sha256 and the held
samples' (offset, size, sha256), so the same selection always names the same folder (two
processes fetching it take the same lock and fetch it once). A whole shard in ``blobs/`` or a
partial shard holding every wanted sample is used as it is, online and offline.

A folder written by ``acciturn download`` records in :data:`DOWNLOAD_RECORD` which shards it
holds whole and which in part (with the keys of their samples); shards it does not list are not
held. :func:`acciturn_data.downloads.download_record` writes that record, :func:`view_holdings`
reads it (for ``acciturn verify`` and the loader, which never import the downloader).
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Deque, Dict, Iterable, List, Optional, Sequence, Set, Tuple

from filelock import FileLock

from .hashing import new_sha256, sha256_bytes
from .format import MANIFEST, UnsafePathError, check_rel_path
from .transfer import ChecksumError, DownloadError, RangeNotSupported, Retry, TransferConfig, summary
from .atomic import read_json_dict, write_atomic

DOWNLOAD_RECORD = "download.json"
HELD = "held.json"
_HELD_FORMAT = "acciturn-partial-shard"
RECORD_FORMAT = "acciturn-download"  # the "format" of a DOWNLOAD_RECORD


class RangeFallbackWarning(UserWarning):
    """A mirror does not serve byte ranges: whole shards are fetched instead."""


class RangeCorrupt(ChecksumError):
    """A sample received in a ranged answer does not match its ``sample_sha256``."""


@dataclass(frozen=True)
class Span:
    """One sample's byte span in its shard: ``[offset, offset + size)``, and its sha256."""

    key: str
    offset: int
    size: int
    sha256: str

    @property
    def end(self) -> int:
        return self.offset + self.size


@dataclass
class Run:
    """Bytes ``[start, end)`` of a shard fetched by one request, covering ``spans``."""

    start: int
    end: int
    spans: List[Span] = field(default_factory=list)


def spans_by_shard(rows: Any) -> Dict[str, Tuple[Span, ...]]:
    """The selected samples of an index table (``pyarrow.Table`` rows) as spans per shard,
    sorted by offset."""
    cols = rows.select(["shard", "key", "sample_offset", "sample_size", "sample_sha256"]).to_pydict()
    out: Dict[str, List[Span]] = {}
    for shard, key, off, size, sha in zip(cols["shard"], cols["key"], cols["sample_offset"], cols["sample_size"],
                                          cols["sample_sha256"]):
        out.setdefault(shard, []).append(Span(key, int(off), int(size), sha))
    return {shard: tuple(sorted(spans, key=lambda s: s.offset)) for shard, spans in out.items()}


def plan_runs(spans: Iterable[Span], gap: Optional[int] = None, max_run: Optional[int] = None,
              config: Optional[TransferConfig] = None) -> List[Run]:
    """Coalesce spans into runs: a span joins the run before it when the gap between them is at
    most ``gap`` bytes and the run stays within ``max_run`` bytes (defaults: ``config``'s
    ``range_gap`` and ``range_max``)."""
    if gap is None or max_run is None:
        config = TransferConfig.of(config)
        gap = config.range_gap if gap is None else gap
        max_run = config.range_max if max_run is None else max_run
    runs: List[Run] = []
    for span in sorted(spans, key=lambda s: s.offset):
        last = runs[-1] if runs else None
        if last is not None and span.offset - last.end <= gap and span.end - last.start <= max_run:
            last.end = max(last.end, span.end)
            last.spans.append(span)
        else:
            runs.append(Run(span.offset, span.end, [span]))
    return runs


def ranged_bytes(spans: Iterable[Span], config: Optional[TransferConfig] = None) -> int:
    """Bytes the runs for ``spans`` transfer."""
    return sum(r.end - r.start for r in plan_runs(spans, config=config))


def wants_whole(spans: Sequence[Span], shard_size: int, config: Optional[TransferConfig] = None) -> bool:
    """True when fetching the whole shard is the better choice (the runs would cover at least
    ``config.range_whole`` of it)."""
    config = TransferConfig.of(config)
    return ranged_bytes(spans, config) >= config.range_whole * shard_size


def set_key(shard_sha256: str, spans: Iterable[Span]) -> str:
    """The folder name of the partial shard of ``shard_sha256`` holding exactly ``spans``."""
    h = new_sha256(shard_sha256.encode())
    for s in sorted(spans, key=lambda s: s.offset):
        h.update(f"\n{s.offset}:{s.size}:{s.sha256}".encode())
    return h.hexdigest()[:32]


def store_dir(config: Optional[TransferConfig] = None) -> Path:
    """Where the cache of ``config`` keeps partial shards."""
    return TransferConfig.of(config).cache / "ranged"


def _read_held(folder: Path, sha256: str, size: Optional[int]) -> Optional[Dict[Tuple[int, int, str], Span]]:
    """The samples a finished partial-shard folder holds, or None when it is not one (missing or
    unreadable sidecar, another shard, or a data file of the wrong size)."""
    meta = read_json_dict(folder / HELD)
    data = folder / sha256
    try:
        if (meta is None or meta.get("format") != _HELD_FORMAT or meta.get("sha256") != sha256
                or not data.is_file() or (size is not None and data.stat().st_size != size)):
            return None
        spans = [Span(str(k), int(o), int(n), str(h)) for k, o, n, h in meta.get("samples", [])]
    except (OSError, TypeError, ValueError):
        return None
    return {(s.offset, s.size, s.sha256): s for s in spans}


def held_spans(path: "str | os.PathLike") -> Optional[List[Span]]:
    """The samples held by the partial shard at ``path`` (its ``held.json``), sorted by offset;
    None when ``path`` is not a partial shard (a whole blob, for instance)."""
    path = Path(path)
    held = _read_held(path.parent, path.name, None)
    return None if held is None else sorted(held.values(), key=lambda s: s.offset)


def _partials(sha256: str, size: Optional[int],
              config: Optional[TransferConfig]) -> Iterable[Tuple[Path, Dict[Tuple[int, int, str], Span]]]:
    folder = store_dir(config) / sha256
    try:
        entries = sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
    except OSError:
        return
    for entry in entries:
        held = _read_held(entry, sha256, size)
        if held is not None:
            yield entry / sha256, held


def find_partial(sha256: str, size: Optional[int], spans: Sequence[Span],
                 config: Optional[TransferConfig] = None) -> Optional[Path]:
    """A finished partial shard of ``sha256`` in the cache of ``config`` that holds every one
    of ``spans``, else None."""
    want = {(s.offset, s.size, s.sha256) for s in spans}
    exact = store_dir(config) / sha256 / set_key(sha256, spans)
    held = _read_held(exact, sha256, size)
    if held is not None and want <= held.keys():
        return exact / sha256
    for path, held in _partials(sha256, size, config):
        if want <= held.keys():
            return path
    return None


def _span_ok(fd: int, span: Span) -> bool:
    data = os.pread(fd, span.size, span.offset)
    return len(data) == span.size and sha256_bytes(data) == span.sha256


def bad_spans(path: "str | os.PathLike", spans: Sequence[Span]) -> List[Span]:
    """The spans whose bytes at ``path`` do not match their sha256 (all of them when it cannot
    be read)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return list(spans)
    try:
        return [s for s in spans if not _span_ok(fd, s)]
    finally:
        os.close(fd)


def remove_partial(path: "str | os.PathLike", config: Optional[TransferConfig] = None) -> None:
    """Delete the partial shard at ``path`` (a file in the ``ranged/`` store of ``config``'s
    cache) and its folder."""
    path = Path(path)
    if store_dir(config).resolve() in path.resolve().parents:
        shutil.rmtree(path.parent, ignore_errors=True)


# -- fetching ----------------------------------------------------------------------------------

RangeReader = Callable[[int, int, Callable[[bytes], None], float], None]
"""``reader(start, end, sink, deadline)``: GET bytes ``[start, end)`` of one file from one mirror
and feed them to ``sink`` as they arrive; raise :class:`RangeNotSupported` when the mirror does
not answer with that range, and stop at ``deadline`` (``time.monotonic()``)."""


def _pwrite_all(fd: int, data: bytes, offset: int) -> None:
    view = memoryview(data)
    while view:
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n


class _RunSink:
    """Receives a run's bytes from ``base`` on; hashes each pending span once it is complete and
    writes it into the partial file when it matches (raises :class:`RangeCorrupt` otherwise)."""

    def __init__(self, fd: int, pending: Deque[Span], name: str) -> None:
        self.fd, self.pending, self.name = fd, pending, name
        self.base = pending[0].offset if pending else 0
        self.buf = bytearray()

    def __call__(self, data: bytes) -> None:
        self.buf += data
        while self.pending:
            span = self.pending[0]
            if span.offset > self.base:  # bytes between samples (tar headers): not kept
                skip = min(len(self.buf), span.offset - self.base)
                del self.buf[:skip]
                self.base += skip
            if self.base + len(self.buf) < span.end:
                return
            chunk = bytes(self.buf[: span.size])
            actual = sha256_bytes(chunk)
            if actual != span.sha256:
                raise RangeCorrupt(f"{self.name}: sample {span.key} (bytes {span.offset}-{span.end}) does not match "
                                   f"its sha256 in the index: expected {span.sha256}, got {actual}")
            _pwrite_all(self.fd, chunk, span.offset)
            del self.buf[: span.size]
            self.base = span.end
            self.pending.popleft()
        self.buf.clear()  # past the last pending span


class _Runs:
    """Fetch runs of one shard from its mirrors into an open partial file."""

    def __init__(self, fd: int, readers: Sequence[Tuple[str, RangeReader]], name: str, config: TransferConfig) -> None:
        self.fd, self.readers, self.name, self.config = fd, list(readers), name, config
        self.no_range: Set[str] = set()
        self.errors: List[str] = []
        self.corrupt = 0
        self.lock = threading.Lock()

    def _note(self, msg: str, corrupt: bool = False) -> None:
        with self.lock:
            self.errors.append(msg)
            self.corrupt += corrupt

    def fetch(self, run: Run) -> bool:
        """True when every span of ``run`` is in the file."""
        pending: Deque[Span] = deque(run.spans)
        for mirror, reader in self.readers:
            retry, second_chance = Retry(self.config), False
            while pending and mirror not in self.no_range:
                start, end = pending[0].offset, max(s.end for s in pending)
                sink = _RunSink(self.fd, pending, self.name)
                try:
                    reader(start, end, sink, time.monotonic() + self.config.deadline(end - start))
                    if pending:
                        raise ConnectionError(f"the answer ended before byte {pending[0].end}")
                except RangeNotSupported as exc:
                    with self.lock:
                        self.no_range.add(mirror)
                    self._note(f"{mirror}: {exc}")
                except RangeCorrupt as exc:
                    self._note(f"{mirror}: {exc} (rejected)", corrupt=True)
                    if second_chance:
                        break
                    second_chance = True
                except Exception as exc:  # noqa: BLE001 - classified below
                    self._note(f"{mirror}: {type(exc).__name__}: {exc}")
                    if not retry.again(exc):
                        break
            if not pending:
                return True
        return False

    def fetch_all(self, runs: Sequence[Run]) -> bool:
        if len(runs) <= 1:
            return all(self.fetch(r) for r in runs)
        with ThreadPoolExecutor(max_workers=min(self.config.range_connections, len(runs))) as pool:  # type: ignore[type-var]
            return all(list(pool.map(self.fetch, runs)))


def fetch_partial(rel: str, sha256: str, size: int, spans: Sequence[Span],
                  readers: Sequence[Tuple[str, RangeReader]], *, name: str,
                  offline: Optional[bool] = None, config: Optional[TransferConfig] = None) -> Optional[Path]:
    """The partial shard of ``rel`` (whole-shard ``sha256`` and ``size``) holding ``spans``,
    fetched with Range requests from ``readers`` (one per mirror, tried in order) where the
    cache does not hold them yet. Returns None when the mirrors do not serve byte ranges
    (the caller fetches the whole shard); raises :class:`DownloadError` /
    :class:`ChecksumError` naming the shard, the samples and every mirror's answer otherwise
    (one line), and :class:`~acciturn_data.transfer.TooLargeError` before creating anything
    when ``size`` is beyond ``config.max_file_bytes``. ``offline`` (default
    ``config.offline``) refuses to fetch. ``config``: the transfer settings (None: built from
    the environment now)."""
    config = TransferConfig.of(config)
    found = find_partial(sha256, size, spans, config)
    if found is not None:
        return found
    config.check_file_size(name, size)
    if config.offline if offline is None else offline:
        raise DownloadError(f"offline: {name}: the cache {config.cache} holds neither the shard nor a partial copy with "
                            f"its {len(spans)} selected samples (e.g. {spans[0].key})")
    key = set_key(sha256, spans)
    root = config.cache
    try:
        for sub in ("partial", "locks", f"ranged/{sha256}"):
            (root / sub).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DownloadError(f"{name}: cannot write to the cache {root} ({exc})") from None
    with FileLock(str(root / "locks" / f"ranged-{sha256}-{key}.lock")):
        found = find_partial(sha256, size, spans, config)  # another process finished it while we waited
        if found is not None:
            return found
        work = root / "partial" / f"ranged-{sha256}-{key}"
        fd = os.open(work, os.O_RDWR | os.O_CREAT, 0o644)
        discard = False  # a partial file without one verified sample is not kept for resuming
        try:
            if os.fstat(fd).st_size != size:
                try:
                    os.ftruncate(fd, size)  # sparse: unwritten bytes are holes
                except OSError as exc:
                    raise DownloadError(f"{name}: cannot make a partial shard of {size} bytes in {work} "
                                        f"({exc.strerror or exc})") from None
            missing = [s for s in spans if not _span_ok(fd, s)]  # resume: verified samples stay
            missing = _copy_from_partials(fd, sha256, size, missing, config)
            runs = _Runs(fd, readers, name, config)
            if not runs.fetch_all(plan_runs(missing, config=config)):
                discard = not any(_span_ok(fd, s) for s in spans)
                if runs.no_range:
                    return None
                cls = ChecksumError if runs.corrupt else DownloadError
                raise cls(f"{name}: selected samples could not be fetched intact from any mirror: {summary(runs.errors)}")
        finally:
            os.close(fd)
            if discard:
                work.unlink(missing_ok=True)
        return _finish(work, sha256, key, rel, size, spans, config)


def _copy_from_partials(fd: int, sha256: str, size: int, missing: List[Span], config: TransferConfig) -> List[Span]:
    """Copy wanted samples that other partial shards of the same shard hold (checked again as
    they are copied); returns the spans still missing."""
    if not missing:
        return missing
    for path, held in _partials(sha256, size, config):
        have = [s for s in missing if (s.offset, s.size, s.sha256) in held]
        if not have:
            continue
        try:
            src = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            for span in have:
                data = os.pread(src, span.size, span.offset)
                if sha256_bytes(data) == span.sha256:
                    _pwrite_all(fd, data, span.offset)
        finally:
            os.close(src)
        missing = [s for s in missing if not _span_ok(fd, s)]
        if not missing:
            break
    return missing


def _finish(work: Path, sha256: str, key: str, rel: str, size: int, spans: Sequence[Span],
            config: TransferConfig) -> Path:
    """Move a completed partial file into the store with its ``held.json`` (caller holds the lock)."""
    final = store_dir(config) / sha256 / key
    tmp = store_dir(config) / sha256 / f".{key}.{os.getpid()}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    os.replace(work, tmp / sha256)
    meta = {"format": _HELD_FORMAT, "shard": rel, "sha256": sha256, "size": size,
            "samples": [[s.key, s.offset, s.size, s.sha256] for s in sorted(spans, key=lambda s: s.offset)]}
    write_atomic(tmp / HELD, json.dumps(meta, indent=1))
    if final.exists():  # an unfinished or damaged copy of ours (it failed the check above)
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final / sha256


# -- the record of a download folder -----------------------------------------------------------

@dataclass
class Holdings:
    """What a download folder holds: files held whole, shards held in part (path -> sample
    keys), files it does not hold; ``problems`` with the record itself; ``notes`` saying what
    the folder does not hold."""

    record: Path
    whole: Set[str]
    partial: Dict[str, Set[str]]
    absent: List[str]
    problems: List[str]
    notes: List[str]

    @staticmethod
    def members(rows: Sequence[Dict[str, Any]]) -> Dict[str, List[Tuple[int, int]]]:
        """Member name -> [(offset, size)] as the index places them (a partial shard has no tar
        headers to read them from; each sample's bytes are checked against its sha256)."""
        from .format import MEMBER_SUFFIX

        return {f"{r['key']}.{suffix}": [(r[f"{m}_offset"], r[f"{m}_size"])] for r in rows
                for m, suffix in MEMBER_SUFFIX.items() if r[f"{m}_offset"] is not None}

    def owns(self, problem: str) -> bool:
        """True for verify's "not listed" problem about the record file itself."""
        return problem.startswith(f"{self.record}:")


def view_holdings(release: Any) -> Optional[Holdings]:
    """For a local folder written by ``acciturn download`` (it has :data:`DOWNLOAD_RECORD`):
    what it holds. None for any other release (a whole release holds everything)."""
    root = getattr(release.files, "root", None)
    if root is None or not (Path(root) / DOWNLOAD_RECORD).is_file():
        return None
    record = Path(root) / DOWNLOAD_RECORD
    meta = read_json_dict(record)
    problems: List[str] = []
    files = meta.get("files") if meta is not None and meta.get("format") == RECORD_FORMAT else None
    if not isinstance(files, dict):
        problems.append(f"{record}: not a download record of acciturn")
        files = {}
    listed = {e["path"]: e for e in release.manifest["files"]}
    keys_by_shard: Dict[str, Set[str]] = {}
    for shard, key in zip(release.index["shard"].to_pylist(), release.index["key"].to_pylist()):
        keys_by_shard.setdefault(shard, set()).add(key)
    whole: Set[str] = set()
    partial: Dict[str, Set[str]] = {}
    for rel, info in files.items():
        try:
            check_rel_path(rel, str(record))
        except UnsafePathError as exc:
            problems.append(str(exc))
            continue
        if rel not in listed:
            problems.append(f"{record}: names {rel}, which {MANIFEST} does not list")
        elif isinstance(info, dict) and info.get("held") == "whole":
            whole.add(rel)
        elif isinstance(info, dict) and info.get("held") == "partial" and isinstance(info.get("keys"), list):
            keys = {str(k) for k in info["keys"]}
            unknown = sorted(keys - keys_by_shard.get(rel, set()))
            if unknown:
                problems.append(f"{record}: {rel} holds sample(s) the index does not place there: {', '.join(unknown[:5])}")
            partial[rel] = keys & keys_by_shard.get(rel, set())
        else:
            problems.append(f"{record}: unreadable entry for {rel}")
    absent = [e["path"] for e in release.manifest["files"] if e["path"] not in whole and e["path"] not in partial]
    for rel in absent:
        if listed[rel].get("role") != "shard":
            whole.add(rel)  # the index and the videos table are always part of a download
    absent = [rel for rel in absent if rel not in whole]
    notes: List[str] = []
    total = release.index.num_rows
    held = sum(len(keys_by_shard.get(r, ())) for r in whole) + sum(len(k) for k in partial.values())
    if absent or partial:
        notes.append(f"{root}: a partial download: holds {held} of {total} samples; not held: "
                     f"{len(absent)} shard(s) not downloaded" + (f" ({', '.join(absent[:3])}"
                                                                   + (", ..." if len(absent) > 3 else "") + ")" if absent else "")
                     + (f", the other samples of {len(partial)} partial shard(s)" if partial else ""))
    return Holdings(record, whole, partial, absent, problems, notes)
