"""Fetching releases from mirrors and the Hugging Face Hub into a content-addressed cache.

Sources:

* ``https://host/path/to/release`` (or ``http://``): the base URL of a release directory;
  several mirrors may be given as a list or a whitespace-separated string and are tried in
  order. With ``version="1.2.0"`` the release is looked up at ``<base>/1.2.0/``.
* ``hf://datasets/OWNER/NAME[@REVISION]``: the files' resolve URLs read with
  ``huggingface_hub``'s HTTP client (``TransferConfig.hf_endpoint`` from ``HF_ENDPOINT``, auth
  from ``HF_TOKEN``). With
  ``version`` and no ``@REVISION`` the tag ``v<version>`` is used (``acciturn publish``
  creates one per release version).
* a release folder on local disk, for :func:`~acciturn_data.download` only
  (:class:`acciturn_data.downloads.FolderFiles`, read with :func:`file_transfer`): its files
  are copied into the cache and checked like downloads.

The two network sources are two small classes behind the
:class:`~acciturn_data.sources.ReleaseFiles` protocol, :class:`MirrorFiles` and
:class:`HubFiles`; what they share (the cache, partial shards, repair, the offline copy of the
manifest) is :class:`RemoteFiles`, and each says only where a file is and which transport
(:mod:`acciturn_data.transfer`) reads it. :func:`remote_files` makes the one a source names.

Settings: every source holds one :class:`~acciturn_data.transfer.TransferConfig` from when it is
made (retries per mirror and their back-off, the deadline of every transfer, the size limits, the
cache, the offline switch; docs/remote.md lists them with their variables and defaults). Limits,
the same for every source: every transfer has a total deadline of ``deadline_s`` plus its size
over ``min_rate``; a mirror that misses it, or sends more bytes than the manifest lists, is left
for the next one. ``manifest.json`` may be at most ``max_manifest_bytes``,
``index.parquet``/``videos.parquet`` at most ``max_index_bytes``, any other file at most
``max_file_bytes`` as the manifest lists it, refused before any file is created.

Cache (``TransferConfig.cache_dir``)::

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
``offline`` (``ACCITURN_OFFLINE=1`` or ``HF_HUB_OFFLINE=1``): nothing is fetched, the cache must hold
everything, and errors name what is missing.
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

from filelock import FileLock
from tqdm import tqdm

from .format import INDEX, MANIFEST, VIDEOS, UnsafePathError, check_rel_path
from .atomic import write_atomic
from .ranged import find_partial, spans_by_shard
from .transfer import (ChecksumError, DeadlineError, DownloadError, RangeNotSupported, Retry,  # noqa: F401
                       TooLargeError, Transfer, TransferConfig, TransferLimitError, blob_ok, blob_path, get_into,
                       hf_transfer, http_transfer, summary)
from .hashing import file_hash, sha256_bytes

__all__ = ["RemoteFiles", "MirrorFiles", "HubFiles", "remote_files", "fetch_urls", "DownloadError", "ChecksumError",
           "blob_path"]


def fetch_urls(
    urls: Sequence[str],
    sha256: str,
    size: Optional[int] = None,
    *,
    name: str = "",
    retries: Optional[int] = None,
    backoff_s: Optional[float] = None,
    timeout_s: Optional[float] = None,
    progress: Optional[bool] = None,
    transfer: Transfer = http_transfer,
    offline: Optional[bool] = None,
    config: Optional[TransferConfig] = None,
) -> Path:
    """The cached blob for ``sha256``, downloading it from the first mirror that sends it intact.

    ``urls`` are alternative locations of the same file, tried in order; each gets ``retries``
    retries on transient errors (back-off ``backoff_s · 2^k``). A mirror whose bytes fail the
    checksum, that runs past the transfer deadline (:meth:`TransferConfig.deadline`) or that
    sends more than ``size`` bytes is left for the next; a ``size`` beyond ``max_file_bytes`` is
    refused before anything is written. ``timeout_s`` bounds each socket operation.
    ``progress=None`` shows a bar only on a terminal. ``transfer`` is how a URL is read (see
    :data:`~acciturn_data.transfer.Transfer`); ``offline`` refuses to fetch what the cache does
    not hold. ``retries``, ``backoff_s``, ``timeout_s`` and ``offline`` left None are
    ``config``'s (None: a config built from the environment now).
    """
    config = TransferConfig.of(config)
    if timeout_s is not None:
        config = dataclasses.replace(config, timeout_s=timeout_s)
    final = config.blob_path(sha256)
    if blob_ok(final, size):
        return final
    config.check_file_size(name or sha256, size)
    if config.offline if offline is None else offline:
        raise DownloadError(f"offline: {name or sha256} (sha256 {sha256}) is not in the cache {config.cache}")
    root = config.cache
    try:
        for sub in ("partial", "locks"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DownloadError(f"{name or sha256}: cannot write to the cache {root} ({exc})") from None
    with FileLock(str(root / "locks" / f"{sha256}.lock")):
        if blob_ok(final, size):  # another process finished it while we waited
            return final
        final.unlink(missing_ok=True)  # a cached copy of the wrong size (ours): fetch it again
        partial = root / "partial" / f"{sha256}.partial"
        errors: List[str] = []
        mismatches = 0
        for url in urls:
            retry, fresh_retry = Retry(config, retries=retries, backoff_s=backoff_s), False
            while True:
                have = partial.stat().st_size if partial.exists() else 0
                bar = tqdm(total=size, initial=have, unit="B", unit_scale=True, desc=name or sha256[:12],
                           disable=None if progress is None else not progress, leave=False)
                try:
                    h = get_into(url, partial, bar, config, size, transfer=transfer)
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
    """What the network sources share (see the module docstring): a release's files fetched
    into the cache of :attr:`transfer` (the source's :class:`~acciturn_data.transfer.TransferConfig`,
    fixed when the source is made). A subclass says where file ``rel`` is (:meth:`_locations`:
    one (mirror, URL) per place, tried in order), which transport reads it (:attr:`transport`)
    and how the source is named (:meth:`describe`); every file is read through that one
    transport, so the limits, deadlines, retries and resuming are the same for every source.
    After :meth:`select`, a shard is fetched as a partial shard holding only the selected
    samples (see :mod:`acciturn_data.ranged`), unless the cache holds the whole shard or most
    of it is selected."""

    network = True  # False for a source on local disk, which the offline switch does not stop
    transport: Transfer = staticmethod(http_transfer)  # type: ignore[assignment]
    bases: List[str] = []  # the mirrors' base URLs (part of the key of the offline manifest copy)

    def __init__(self, transfer: Optional[TransferConfig] = None) -> None:
        self.transfer = TransferConfig.of(transfer)
        self._wanted: Dict[str, tuple] = {}  # shard -> spans of its selected samples
        self._no_range: set = set()  # mirrors seen answering a Range request with the whole file

    # -- what a subclass says -----------------------------------------------------------------

    def describe(self) -> str:
        raise NotImplementedError

    def _locations(self, rel: str, sha256: Optional[str] = None) -> List[Tuple[str, str]]:
        """(mirror, URL) of file ``rel`` at every mirror, in the order they are tried."""
        raise NotImplementedError

    # -- shared --------------------------------------------------------------------------------

    def select(self, rows: Any) -> None:
        """Fetch only the samples in ``rows`` (rows of the index) from now on: each shard that
        holds some becomes a partial shard with those samples' byte spans."""

        self._wanted = spans_by_shard(rows)

    def wanted(self, rel: str) -> Optional[tuple]:
        """The spans :meth:`select` chose in shard ``rel`` (None: the whole file)."""
        return self._wanted.get(rel)

    def local_copy(self, rel: str, sha256: str, size: Optional[int]) -> Optional[Path]:
        """The cached whole blob of ``rel``, or a partial shard holding its selected samples."""
        blob = self.transfer.blob_path(sha256)
        if blob_ok(blob, size):
            return blob
        spans = self._wanted.get(rel)
        if spans:
            return find_partial(sha256, size, spans, self.transfer)
        return None

    def _offline(self) -> bool:
        return self.network and bool(self.transfer.offline)

    def _range_readers(self, rel: str, sha256: Optional[str] = None) -> List[tuple]:
        """(mirror, reader) pairs serving byte ranges of ``rel`` (see :data:`ranged.RangeReader`)."""
        transport, timeout = self.transport, self.transfer.timeout_s

        def reader(url: str) -> Callable:
            def read(start: int, end: int, sink: Callable[[bytes], None], deadline: float) -> None:
                transport(url, start, sink, limit=end, deadline=deadline, timeout=timeout, on_restart=lambda: None,
                          end=end)
            return read

        return [(mirror, reader(url)) for mirror, url in self._locations(rel, sha256) if mirror not in self._no_range]

    def _manifest_cache(self) -> Path:
        key = sha256_bytes(self.describe().encode() + b"\0" + "\n".join(self.bases).encode())[:32]
        return self.transfer.cache / "manifests" / key / MANIFEST

    def manifest_bytes(self) -> bytes:
        cached = self._manifest_cache()
        if self.transfer.offline:
            if not cached.is_file():
                raise DownloadError(f"offline: no cached {MANIFEST} for {self.describe()} in {self.transfer.cache}")
            return cached.read_bytes()
        data = self._fetch_unhashed(MANIFEST, self.transfer.max_manifest_bytes)  # type: ignore[arg-type]
        try:  # kept for offline use; a read-only cache simply keeps its older copy
            if not (cached.is_file() and cached.read_bytes() == data):
                cached.parent.mkdir(parents=True, exist_ok=True)
                write_atomic(cached, data)
        except OSError:
            pass
        return data

    def _fetch_unhashed(self, rel: str, limit: int) -> bytes:
        """``rel`` from the first mirror that sends it whole: at most ``limit`` bytes, within the
        deadline; :class:`DownloadError` says in one line why each failed."""
        errors = []
        for _, url in self._locations(rel):
            retry = Retry(self.transfer)
            while True:
                chunks: List[bytes] = []
                try:
                    self.transport(url, 0, chunks.append, limit=limit, deadline=time.monotonic() + self.transfer.deadline(None),
                                   timeout=self.transfer.timeout_s, on_restart=chunks.clear)
                    return b"".join(chunks)
                except Exception as exc:  # noqa: BLE001
                    errors.append(f"{url}: {type(exc).__name__}: {exc}")
                    if not retry.again(exc):
                        break
        raise DownloadError(f"{self.describe()}: cannot fetch {rel}: {summary(errors)}")

    def fetch(self, rel: str, sha256: Optional[str] = None, size: Optional[int] = None) -> Path:
        """The cached blob of release file ``rel`` (fetched first when missing or of the wrong
        size). A ``size`` beyond ``max_file_bytes`` (``max_index_bytes`` for the index and video
        tables) is refused before anything is written."""
        try:
            check_rel_path(rel, f"{self.describe()}/{MANIFEST}")
        except UnsafePathError as exc:
            raise DownloadError(str(exc)) from None
        if sha256 is None:
            raise DownloadError(f"{self.describe()}: {rel} has no checksum in the manifest")
        final = self.transfer.blob_path(sha256)
        if blob_ok(final, size):
            return final
        self.transfer.check_file_size(f"{self.describe()}/{rel}", size, table=rel in (INDEX, VIDEOS))
        spans = self._wanted.get(rel)
        if spans and size is not None:
            from . import ranged

            if not ranged.wants_whole(spans, size, self.transfer):
                local = ranged.find_partial(sha256, size, spans, self.transfer)
                if local is not None:
                    return local
                readers = self._range_readers(rel, sha256)
                path = ranged.fetch_partial(rel, sha256, size, spans, readers, name=f"{self.describe()}/{rel}",
                                            offline=self._offline(), config=self.transfer) if readers else None
                if path is not None:
                    return path
                if readers:  # said once per source: later shards go straight to whole files
                    self._no_range.update(m for m, _ in readers)
                    warnings.warn(f"{self.describe()}: the server does not serve byte ranges; fetching whole shards "
                                  f"(from {rel} on)", ranged.RangeFallbackWarning, stacklevel=2)
        return self._fetch_whole(rel, sha256, size)

    def _fetch_whole(self, rel: str, sha256: str, size: Optional[int]) -> Path:
        return fetch_urls([url for _, url in self._locations(rel, sha256)], sha256, size, name=f"{self.describe()}/{rel}",
                          transfer=self.transport, offline=self._offline(), config=self.transfer)

    def repair(self, rel: str, sha256: str, size: Optional[int] = None) -> bool:
        """Hash the cached blob of ``rel``; when its bytes are not ``sha256``, delete it and fetch
        it again (True). False when the cached copy is intact. For a partial shard the selected
        samples' bytes are hashed, and a corrupt partial shard is deleted and fetched again."""
        final = self.transfer.blob_path(sha256)
        spans = self._wanted.get(rel)
        if spans and not blob_ok(final, size):
            from . import ranged

            local = ranged.find_partial(sha256, size, spans, self.transfer)
            if local is not None:
                bad = ranged.bad_spans(local, spans)
                if not bad:
                    return False
                if self._offline():
                    raise DownloadError(f"{local}: the cached partial copy of {self.describe()}/{rel} is corrupt "
                                        f"(sample {bad[0].key}) and the cache is offline")
                ranged.remove_partial(local, self.transfer)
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


class MirrorFiles(RemoteFiles):
    """A release behind ``http(s)://`` mirrors: ``bases`` are the mirrors' base URLs (the
    release's folder at each, ``/<version>`` already added), tried in order."""

    transport = staticmethod(http_transfer)  # type: ignore[assignment]

    def __init__(self, bases: Sequence[str], transfer: Optional[TransferConfig] = None) -> None:
        super().__init__(transfer)
        self.bases = list(bases)

    def describe(self) -> str:
        return self.bases[0] if len(self.bases) == 1 else f"{self.bases[0]} (+{len(self.bases) - 1} mirrors)"

    def _locations(self, rel: str, sha256: Optional[str] = None) -> List[Tuple[str, str]]:
        return [(base, f"{base}/{rel}") for base in self.bases]


class HubFiles(RemoteFiles):
    """A release in the Hugging Face Hub dataset repository ``repo`` (``OWNER/NAME``) at
    ``revision`` (None: the default branch), read with ``huggingface_hub``'s HTTP client on each
    file's resolve URL at ``TransferConfig.hf_endpoint``."""

    transport = staticmethod(hf_transfer)  # type: ignore[assignment]

    def __init__(self, repo: str, revision: Optional[str] = None, transfer: Optional[TransferConfig] = None) -> None:
        super().__init__(transfer)
        self.repo, self.revision = repo, revision
        self.bases = []

    def describe(self) -> str:
        return f"hf://datasets/{self.repo}" + (f"@{self.revision}" if self.revision else "")

    def _locations(self, rel: str, sha256: Optional[str] = None) -> List[Tuple[str, str]]:
        from huggingface_hub import hf_hub_url

        return [(self.describe(), hf_hub_url(self.repo, rel, repo_type="dataset", revision=self.revision,
                                             endpoint=self.transfer.hf_endpoint or None))]


def remote_files(source: Union[str, Sequence[str]], version: Optional[str] = None,
                 transfer: Optional[TransferConfig] = None) -> RemoteFiles:
    """The network source ``source`` names: ``hf://datasets/OWNER/NAME[@REVISION]``
    (:class:`HubFiles`; with ``version`` and no revision, the tag ``v<version>``) or one or more
    ``http(s)://`` base URLs, as a list or a whitespace-separated string (:class:`MirrorFiles`;
    with ``version``, ``<base>/<version>``). ``transfer``: its settings (None: built from the
    environment now). Anything else raises :class:`ValueError`."""
    urls = source.split() if isinstance(source, str) else list(source)
    if len(urls) == 1 and urls[0].startswith("hf://"):
        rest = urls[0][len("hf://"):]
        if not rest.startswith("datasets/"):
            raise ValueError(f"{urls[0]}: expected hf://datasets/OWNER/NAME[@REVISION]")
        repo, _, revision = rest[len("datasets/"):].partition("@")
        if repo.count("/") != 1:
            raise ValueError(f"{urls[0]}: expected hf://datasets/OWNER/NAME[@REVISION]")
        return HubFiles(repo, revision or (f"v{version}" if version else None), transfer)
    bad = [u for u in urls if not u.startswith(("http://", "https://"))]
    if bad or not urls:
        raise ValueError(f"unsupported source(s) {bad or urls}: use a directory, http(s):// URLs or hf://datasets/...")
    return MirrorFiles([u.rstrip("/") + (f"/{version}" if version else "") for u in urls], transfer)
