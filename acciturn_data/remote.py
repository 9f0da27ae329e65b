"""Fetching releases from mirrors and the Hugging Face Hub into a content-addressed cache.

Sources:

* ``https://host/path/to/release`` (or ``http://``): the base URL of a release directory;
  several mirrors may be given as a list or a whitespace-separated string and are tried in
  order. With ``version="1.2.0"`` the release is looked up at ``<base>/1.2.0/``.
* ``hf://datasets/OWNER/NAME[@REVISION]``: the files' resolve URLs read with
  ``huggingface_hub``'s HTTP client (honours ``HF_ENDPOINT`` and ``HF_TOKEN``). With
  ``version`` and no ``@REVISION`` the tag ``v<version>`` is used (``acciturn publish``
  creates one per release version).
* a release folder on local disk, for :func:`~acciturn_data.download` only
  (:class:`acciturn_data.downloads.FolderFiles`, read with :func:`file_transfer`): its files
  are copied into the cache and checked like downloads.

Retries: ``$ACCITURN_RETRIES`` (default 4) per mirror, back-off from ``$ACCITURN_BACKOFF``
seconds (default 0.5), doubling. Limits, the same for every source: every transfer has a total deadline of
``$ACCITURN_DEADLINE`` seconds (default 60) plus its size over ``$ACCITURN_MIN_RATE`` bytes/s
(default 50000); a mirror that misses it, or sends more bytes than the manifest lists, is left for
the next one. ``manifest.json`` may be at most ``$ACCITURN_MAX_MANIFEST_BYTES`` (default 16 MiB),
``index.parquet``/``videos.parquet`` at most ``$ACCITURN_MAX_INDEX_BYTES`` (default 1 GiB), any
other file at most ``$ACCITURN_MAX_FILE_BYTES`` (default 64 GiB) as the manifest lists it,
refused before any file is created.

Cache (``$ACCITURN_CACHE``, default the user cache directory)::

    blobs/<sha256[:2]>/<sha256>      every file, keyed by its content hash from the manifest
    manifests/<key>/manifest.json    the last manifest fetched for a source (for offline use)
    partial/, locks/                 in-flight downloads and their file locks

Each file is hashed while it downloads and moved into ``blobs/`` (atomic rename) only when
its sha256 matches the manifest; a mismatch deletes the partial file and tries the next mirror,
and when no mirror sends the right bytes :class:`ChecksumError` names the file and every hash
received. A cached blob of the wrong size is fetched again; a blob whose bytes fail a checksum
when read (or when ``download`` re-hashes it) is deleted and fetched again. A read-only cache
that holds everything needed works, online or offline. Interrupted transfers resume with HTTP
``Range`` from the partial file; transient errors are retried with exponential back-off
before the next mirror is tried; a file lock keeps two processes from fetching the same blob.
``ACCITURN_OFFLINE=1`` or ``HF_HUB_OFFLINE=1``: nothing is fetched, the cache must hold
everything, and errors name what is missing.
"""

from __future__ import annotations

import http.client
import os
import time
import urllib.error
import urllib.request
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

from filelock import FileLock
from tqdm import tqdm

from .format import MANIFEST, UnsafePathError, check_rel_path
from .atomic import write_atomic
from .ranged import RangeNotSupported, find_partial, spans_by_shard
from .transfer import (CHUNK, ChecksumError, DeadlineError, DownloadError, Retry, TooLargeError,  # noqa: F401
                       TransferLimitError, blob_ok as _blob_ok, blob_path, cache_dir, check_file_size, is_offline,
                       max_manifest_bytes, summary, transfer_deadline_s)
from .hashing import file_hash, new_sha256, sha256_bytes

Transfer = Callable[..., bool]
"""``transfer(url, have, sink, *, limit, deadline, timeout, on_restart, end=None) -> bool``: one
GET of ``url`` from byte ``have``, its body fed to ``sink``, under the limits of
:func:`_transfer` (which documents the arguments). There is one per kind of source: HTTP
(:func:`_transfer`), the Hub's client (:func:`_hf_transfer`) and a local file
(:func:`file_transfer`), so that every source has the same size limits, deadline and resuming."""


def _range_header(url: str, have: int, end: Optional[int], deadline: float) -> Tuple[float, Optional[str]]:
    """The seconds left before ``deadline`` (raising :class:`DeadlineError` when none are) and the
    Range header for bytes ``[have, end)`` (``None``: the whole body)."""
    total_s = deadline - time.monotonic()
    if total_s <= 0:
        raise DeadlineError(f"{url}: transfer deadline passed before the transfer started")
    return total_s, f"bytes={have}-{end - 1}" if end is not None else f"bytes={have}-" if have else None


class _Body:
    """One answer's body on its way to ``sink``: counted against ``limit`` (bytes of the whole
    file) and the clock against ``deadline`` (``time.monotonic()``), ``total_s`` seconds after
    the transfer started."""

    def __init__(self, url: str, have: int, sink: Callable[[bytes], None], limit: Optional[int], deadline: float,
                 total_s: float) -> None:
        self.url, self.have, self.sink, self.limit, self.deadline, self.total_s = url, have, sink, limit, deadline, total_s
        self.got = 0

    def answer(self, status: int, length: Optional[str], content_range: Optional[str], end: Optional[int],
               on_restart: Callable[[], None]) -> None:
        """Check the status and headers before any byte of the body is read."""
        if end is not None:
            _check_range(self.url, status, content_range, self.have, end)
        elif self.have and status != 206:  # the server ignored Range: start over
            on_restart()
            self.have = 0
        if self.limit is not None and length is not None and length.isdigit() and self.have + int(length) > self.limit:
            raise TooLargeError(f"{self.url}: the server announces {self.have + int(length)} bytes, more than the "
                                f"{self.limit} allowed")

    def late(self) -> DeadlineError:
        return DeadlineError(f"{self.url}: transfer deadline of {self.total_s:.0f} s passed after "
                             f"{self.have + self.got} bytes (ACCITURN_DEADLINE, ACCITURN_MIN_RATE)")

    def left(self) -> float:
        """Seconds left; raises :class:`DeadlineError` when none are."""
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise self.late()
        return left

    def feed(self, data: bytes) -> None:
        self.got += len(data)
        if self.limit is not None and self.have + self.got > self.limit:
            raise TooLargeError(f"{self.url}: the server sent more than the {self.limit} bytes allowed")
        self.sink(data)

    def done(self, length: Optional[str]) -> None:
        """After the last byte: a body shorter than announced is a cut transfer."""
        if length is not None and length.isdigit() and self.got < int(length):
            raise http.client.IncompleteRead(b"", int(length) - self.got)


def _transfer(url: str, have: int, sink: Callable[[bytes], None], *, limit: Optional[int], deadline: float,
              timeout: float, on_restart: Callable[[], None], end: Optional[int] = None) -> bool:
    """GET ``url`` (from byte ``have`` with a Range request) and feed the body to ``sink``.

    Returns False when the server answered 416 to a resume (nothing left to send). Raises
    :class:`TransferLimitError` when the whole file would exceed ``limit`` bytes or the clock
    passes ``deadline`` (``time.monotonic()``); ``on_restart`` is called when the server ignores
    Range and sends the whole body. A cut transfer raises ``IncompleteRead``. With ``end`` only
    bytes ``[have, end)`` are asked for, and a server that does not answer with exactly that range
    raises :class:`~acciturn_data.ranged.RangeNotSupported` before any body is read."""
    total_s, rng = _range_header(url, have, end, deadline)
    request = urllib.request.Request(url, headers={"Range": rng} if rng else {})
    try:
        response = urllib.request.urlopen(request, timeout=min(timeout, total_s))
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have and end is None:
            return False
        raise
    with response:
        body = _Body(url, have, sink, limit, deadline, total_s)
        length = response.headers.get("Content-Length")
        body.answer(response.status, length, response.headers.get("Content-Range"), end, on_restart)
        sock = getattr(getattr(getattr(response, "fp", None), "raw", None), "_sock", None)
        while True:
            left = body.left()
            if sock is not None:  # no single read may outlast the deadline
                sock.settimeout(max(0.05, min(timeout, left)))
            try:
                data = response.read1(CHUNK)  # at most one socket read, so the deadline is checked often
            except TimeoutError:
                if time.monotonic() >= deadline - 0.1:
                    raise body.late() from None
                raise
            if not data:
                break
            body.feed(data)
        body.done(length)
    return True


def _hf_transfer(url: str, have: int, sink: Callable[[bytes], None], *, limit: Optional[int], deadline: float,
                 timeout: float, on_restart: Callable[[], None], end: Optional[int] = None) -> bool:
    """:func:`_transfer` through ``huggingface_hub``'s own HTTP client (its session, proxies and
    auth headers from ``HF_TOKEN``); retries are :class:`~acciturn_data.transfer.Retry`'s, as for
    every source. No single read waits longer than the time left when the answer began."""
    from huggingface_hub.utils import build_hf_headers, hf_raise_for_status, http_stream_backoff

    total_s, rng = _range_header(url, have, end, deadline)
    headers = {**build_hf_headers(), **({"Range": rng} if rng else {})}
    with http_stream_backoff("GET", url, headers=headers, max_retries=0, timeout=max(0.05, min(timeout, total_s))) \
            as response:
        if response.status_code == 416 and have and end is None:
            return False
        hf_raise_for_status(response)
        body = _Body(url, have, sink, limit, deadline, total_s)
        length = response.headers.get("Content-Length")
        body.answer(response.status_code, length, response.headers.get("Content-Range"), end, on_restart)
        for data in response.iter_bytes():
            body.left()
            if data:
                body.feed(data)
        body.done(length)
    return True


def file_transfer(url: str, have: int, sink: Callable[[bytes], None], *, limit: Optional[int], deadline: float,
                  timeout: float, on_restart: Callable[[], None], end: Optional[int] = None) -> bool:
    """:func:`_transfer` from a local file (``url`` is its path): bytes ``[have, end)`` of it, or
    from ``have`` to its end (False when nothing is left). A file shorter than ``end`` is a
    :class:`DownloadError` (not retried: a file on disk does not grow by asking again)."""
    total_s, _ = _range_header(url, have, end, deadline)
    with open(url, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if end is None and have and have >= size:
            return False
        if end is not None and end > size:
            raise DownloadError(f"{url}: {size} bytes, shorter than the {end} that the index places samples in")
        stop = size if end is None else end
        body = _Body(url, have, sink, limit, deadline, total_s)
        body.answer(206 if have or end is not None else 200, str(stop - have), f"bytes {have}-{stop - 1}/{size}", end,
                    on_restart)
        f.seek(have)
        while have + body.got < stop:
            body.left()
            data = f.read(min(CHUNK, stop - have - body.got))
            if not data:
                break
            body.feed(data)
        body.done(str(stop - have))
    return True


def _check_range(url: str, status: int, content_range: Optional[str], start: int, end: int) -> None:
    """Raise :class:`~acciturn_data.ranged.RangeNotSupported` unless the answer is a 206 for
    bytes ``[start, end)`` (a partial answer ending early is allowed: it is resumed)."""

    if status != 206:
        raise RangeNotSupported(f"{url}: asked for bytes {start}-{end - 1}, the server answered {status} "
                                "(it does not serve byte ranges)")
    got = (content_range or "").replace("bytes ", "").split("/")[0].split("-")
    if len(got) != 2 or not got[0].isdigit() or int(got[0]) != start or not got[1].isdigit() or int(got[1]) >= end:
        raise RangeNotSupported(f"{url}: asked for bytes {start}-{end - 1}, the server sent {content_range!r}")


def _http_get(url: str, partial: Path, bar: Optional[tqdm], timeout: float, size: Optional[int] = None,
              deadline: Optional[float] = None, transfer: Transfer = _transfer) -> Any:
    """Fetch ``url`` into ``partial`` with ``transfer``, resuming from its current length with a
    Range request; returns the sha256 of the whole file. Raises on a cut transfer (the partial
    file stays), and :class:`TransferLimitError` past ``deadline`` (the partial file stays, to be
    resumed) or when more than ``size`` bytes come (the partial file is deleted)."""
    have = partial.stat().st_size if partial.exists() else 0
    if size is not None and have > size:
        partial.unlink()
        have = 0
    state = {"h": file_hash(partial) if have else new_sha256()}
    f = open(partial, "ab", buffering=0)

    def restart() -> None:
        f.truncate(0)
        state["h"] = new_sha256()
        if bar is not None:
            bar.reset()

    def sink(data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[f.write(view) or 0:]
        state["h"].update(data)
        if bar is not None:
            bar.update(len(data))

    try:
        transfer(url, have, sink, limit=size, deadline=deadline or time.monotonic() + transfer_deadline_s(size),
                 timeout=timeout, on_restart=restart)
    except TooLargeError:
        f.close()
        partial.unlink(missing_ok=True)
        raise
    finally:
        f.close()
    return state["h"]


def fetch_urls(
    urls: Sequence[str],
    sha256: str,
    size: Optional[int] = None,
    *,
    name: str = "",
    retries: Optional[int] = None,
    backoff_s: Optional[float] = None,
    timeout_s: float = 60.0,
    progress: Optional[bool] = None,
    transfer: Transfer = _transfer,
    offline: Optional[bool] = None,
) -> Path:
    """The cached blob for ``sha256``, downloading it from the first mirror that sends it intact.

    ``urls`` are alternative locations of the same file, tried in order; each gets ``retries``
    retries on transient errors (back-off ``backoff_s · 2^k``). A mirror whose bytes fail the
    checksum, that runs past the transfer deadline (:func:`transfer_deadline_s`) or that sends
    more than ``size`` bytes is left for the next; a ``size`` beyond
    :func:`~acciturn_data.transfer.max_file_bytes` is refused before anything is written.
    ``timeout_s`` bounds each socket operation. ``progress=None`` shows a bar only on a terminal.
    ``transfer`` is how a URL is read (see :data:`Transfer`); ``offline`` (default
    :func:`is_offline`) refuses to fetch what the cache does not hold.
    """
    final = blob_path(sha256)
    if _blob_ok(final, size):
        return final
    check_file_size(name or sha256, size)
    if is_offline() if offline is None else offline:
        raise DownloadError(f"offline: {name or sha256} (sha256 {sha256}) is not in the cache {cache_dir()}")
    root = cache_dir()
    try:
        for sub in ("partial", "locks"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DownloadError(f"{name or sha256}: cannot write to the cache {root} ({exc})") from None
    with FileLock(str(root / "locks" / f"{sha256}.lock")):
        if _blob_ok(final, size):  # another process finished it while we waited
            return final
        final.unlink(missing_ok=True)  # a cached copy of the wrong size (ours): fetch it again
        partial = root / "partial" / f"{sha256}.partial"
        errors: List[str] = []
        mismatches = 0
        for url in urls:
            retry, fresh_retry = Retry(retries, backoff_s), False
            while True:
                have = partial.stat().st_size if partial.exists() else 0
                bar = tqdm(total=size, initial=have, unit="B", unit_scale=True, desc=name or sha256[:12],
                           disable=None if progress is None else not progress, leave=False)
                try:
                    h = _http_get(url, partial, bar, timeout_s, size, transfer=transfer)
                except Exception as exc:  # noqa: BLE001 - classified below
                    errors.append(f"{url}: {type(exc).__name__}: {exc}")
                    if not retry.again(exc):
                        break
                    continue
                finally:
                    bar.close()
                actual = h.hexdigest()
                if actual == sha256:
                    os.replace(partial, final)
                    return final
                partial.unlink(missing_ok=True)
                mismatches += 1
                errors.append(f"{url}: sha256 mismatch: expected {sha256}, got {actual} (the partial download was deleted)")
                if have and not fresh_retry:  # the resumed part may be what was wrong: once more from scratch
                    fresh_retry = True
                    continue
                break
        cls = ChecksumError if mismatches else DownloadError
        raise cls(f"{name or sha256}: could not be fetched intact from any mirror: {summary(errors)}")


class RemoteFiles:
    """File access for a release behind mirrors or on the Hub (see the module docstring).

    ``kind`` is ``"http"`` (``bases``: the mirrors' base URLs) or ``"hf"`` (``repo`` at
    ``revision``). Every file is read through one :data:`Transfer` per kind, so the limits,
    deadlines, retries and resuming are the same for both. After :meth:`select`, a shard is
    fetched as a partial shard holding only the selected samples (see
    :mod:`acciturn_data.ranged`), unless the cache holds the whole shard or most of it is
    selected."""

    network = True  # False for a source on local disk, which the offline switch does not stop

    def __init__(self, kind: str, bases: List[str], repo: Optional[str] = None, revision: Optional[str] = None) -> None:
        self.kind, self.bases, self.repo, self.revision = kind, bases, repo, revision
        self._wanted: Dict[str, tuple] = {}  # shard -> spans of its selected samples
        self._no_range: set = set()  # mirrors seen answering a Range request with the whole file

    def select(self, rows: Any) -> None:
        """Fetch only the samples in ``rows`` (rows of the index) from now on: each shard that
        holds some becomes a partial shard with those samples' byte spans."""

        self._wanted = spans_by_shard(rows)

    def wanted(self, rel: str) -> Optional[tuple]:
        """The spans :meth:`select` chose in shard ``rel`` (None: the whole file)."""
        return self._wanted.get(rel)

    def local_copy(self, rel: str, sha256: str, size: Optional[int]) -> Optional[Path]:
        """The cached whole blob of ``rel``, or a partial shard holding its selected samples."""
        if _blob_ok(blob_path(sha256), size):
            return blob_path(sha256)
        spans = self._wanted.get(rel)
        if spans:

            return find_partial(sha256, size, spans)
        return None

    def _offline(self) -> bool:
        return self.network and is_offline()

    def _transport(self) -> Transfer:
        return _hf_transfer if self.kind == "hf" else _transfer

    def _locations(self, rel: str, sha256: Optional[str] = None) -> List[Tuple[str, str]]:
        """(mirror, URL) of file ``rel`` at every mirror, in the order they are tried."""
        if self.kind == "hf":
            from huggingface_hub import hf_hub_url

            return [(self.describe(), hf_hub_url(self.repo, rel, repo_type="dataset", revision=self.revision,
                                                 endpoint=os.environ.get("HF_ENDPOINT") or None))]
        return [(base, f"{base}/{rel}") for base in self.bases]

    def _range_readers(self, rel: str, sha256: Optional[str] = None) -> List[tuple]:
        """(mirror, reader) pairs serving byte ranges of ``rel`` (see :data:`ranged.RangeReader`)."""
        transfer = self._transport()

        def reader(url: str) -> Callable:
            def read(start: int, end: int, sink: Callable[[bytes], None], deadline: float) -> None:
                transfer(url, start, sink, limit=end, deadline=deadline, timeout=60.0, on_restart=lambda: None, end=end)
            return read

        return [(mirror, reader(url)) for mirror, url in self._locations(rel, sha256) if mirror not in self._no_range]

    @classmethod
    def for_source(cls, source: Union[str, Sequence[str]], version: Optional[str] = None) -> "RemoteFiles":
        urls = source.split() if isinstance(source, str) else list(source)
        if len(urls) == 1 and urls[0].startswith("hf://"):
            rest = urls[0][len("hf://"):]
            if not rest.startswith("datasets/"):
                raise ValueError(f"{urls[0]}: expected hf://datasets/OWNER/NAME[@REVISION]")
            repo, _, revision = rest[len("datasets/"):].partition("@")
            if repo.count("/") != 1:
                raise ValueError(f"{urls[0]}: expected hf://datasets/OWNER/NAME[@REVISION]")
            return cls("hf", [], repo, revision or (f"v{version}" if version else None))
        bad = [u for u in urls if not u.startswith(("http://", "https://"))]
        if bad or not urls:
            raise ValueError(f"unsupported source(s) {bad or urls}: use a directory, http(s):// URLs or hf://datasets/...")
        bases = [u.rstrip("/") + (f"/{version}" if version else "") for u in urls]
        return cls("http", bases)

    def describe(self) -> str:
        if self.kind == "hf":
            return f"hf://datasets/{self.repo}" + (f"@{self.revision}" if self.revision else "")
        return self.bases[0] if len(self.bases) == 1 else f"{self.bases[0]} (+{len(self.bases) - 1} mirrors)"

    def _manifest_cache(self) -> Path:
        key = sha256_bytes(self.describe().encode() + b"\0" + "\n".join(self.bases).encode())[:32]
        return cache_dir() / "manifests" / key / MANIFEST

    def manifest_bytes(self) -> bytes:
        cached = self._manifest_cache()
        if is_offline():
            if not cached.is_file():
                raise DownloadError(f"offline: no cached {MANIFEST} for {self.describe()} in {cache_dir()}")
            return cached.read_bytes()
        data = self._fetch_unhashed(MANIFEST, max_manifest_bytes())
        try:  # kept for offline use; a read-only cache simply keeps its older copy
            if not (cached.is_file() and cached.read_bytes() == data):
                cached.parent.mkdir(parents=True, exist_ok=True)
                write_atomic(cached, data)
        except OSError:
            pass
        return data

    def _fetch_unhashed(self, rel: str, limit: int) -> bytes:
        """``rel`` from the first mirror that sends it whole: at most ``limit`` bytes, within
        ``$ACCITURN_DEADLINE`` seconds; :class:`DownloadError` says in one line why each failed."""
        errors = []
        transfer = self._transport()
        for _, url in self._locations(rel):
            retry = Retry()
            while True:
                chunks: List[bytes] = []
                try:
                    transfer(url, 0, chunks.append, limit=limit, deadline=time.monotonic() + transfer_deadline_s(None),
                             timeout=60.0, on_restart=chunks.clear)
                    return b"".join(chunks)
                except Exception as exc:  # noqa: BLE001
                    errors.append(f"{url}: {type(exc).__name__}: {exc}")
                    if not retry.again(exc):
                        break
        raise DownloadError(f"{self.describe()}: cannot fetch {rel}: {summary(errors)}")

    def fetch(self, rel: str, sha256: Optional[str] = None, size: Optional[int] = None) -> Path:
        """The cached blob of release file ``rel`` (fetched first when missing or of the wrong
        size). A ``size`` beyond :func:`~acciturn_data.transfer.max_file_bytes` is refused
        before anything is written."""
        try:
            check_rel_path(rel, f"{self.describe()}/{MANIFEST}")
        except UnsafePathError as exc:
            raise DownloadError(str(exc)) from None
        if sha256 is None:
            raise DownloadError(f"{self.describe()}: {rel} has no checksum in the manifest")
        final = blob_path(sha256)
        if _blob_ok(final, size):
            return final
        check_file_size(f"{self.describe()}/{rel}", size)
        spans = self._wanted.get(rel)
        if spans and size is not None:
            from . import ranged

            if not ranged.wants_whole(spans, size):
                local = ranged.find_partial(sha256, size, spans)
                if local is not None:
                    return local
                readers = self._range_readers(rel, sha256)
                path = ranged.fetch_partial(rel, sha256, size, spans, readers, name=f"{self.describe()}/{rel}",
                                            offline=self._offline()) if readers else None
                if path is not None:
                    return path
                if readers:  # said once per source: later shards go straight to whole files
                    self._no_range.update(m for m, _ in readers)
                    warnings.warn(f"{self.describe()}: the server does not serve byte ranges; fetching whole shards "
                                  f"(from {rel} on)", ranged.RangeFallbackWarning, stacklevel=2)
        return self._fetch_whole(rel, sha256, size)

    def _fetch_whole(self, rel: str, sha256: str, size: Optional[int]) -> Path:
        return fetch_urls([url for _, url in self._locations(rel, sha256)], sha256, size, name=f"{self.describe()}/{rel}",
                          transfer=self._transport(), offline=self._offline())

    def repair(self, rel: str, sha256: str, size: Optional[int] = None) -> bool:
        """Hash the cached blob of ``rel``; when its bytes are not ``sha256``, delete it and fetch
        it again (True). False when the cached copy is intact. For a partial shard the selected
        samples' bytes are hashed, and a corrupt partial shard is deleted and fetched again."""
        final = blob_path(sha256)
        spans = self._wanted.get(rel)
        if spans and not _blob_ok(final, size):
            from . import ranged

            local = ranged.find_partial(sha256, size, spans)
            if local is not None:
                bad = ranged.bad_spans(local, spans)
                if not bad:
                    return False
                if self._offline():
                    raise DownloadError(f"{local}: the cached partial copy of {self.describe()}/{rel} is corrupt "
                                        f"(sample {bad[0].key}) and the cache is offline")
                ranged.remove_partial(local)
            self.fetch(rel, sha256, size)
            return True
        if final.is_file() and file_hash(final).hexdigest() == sha256:
            return False
        where = f"{self.describe()}/{rel}"
        if self._offline():
            raise DownloadError(f"{final}: the cached copy of {where} is corrupt and the cache is offline")
        try:
            final.unlink(missing_ok=True)
        except OSError as exc:
            raise DownloadError(f"{final}: the cached copy of {where} is corrupt and cannot be replaced ({exc})") from None
        self.fetch(rel, sha256, size)
        return True
