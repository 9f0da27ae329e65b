"""Fetching releases from mirrors and the Hugging Face Hub into a content-addressed cache.

Sources:

* ``https://host/path/to/release`` (or ``http://``): the base URL of a release directory;
  several mirrors may be given as a list or a whitespace-separated string and are tried in
  order. With ``version="1.2.0"`` the release is looked up at ``<base>/1.2.0/``.
* ``hf://datasets/OWNER/NAME[@REVISION]``: through ``huggingface_hub`` (honours
  ``HF_ENDPOINT`` and ``HF_TOKEN``). With ``version`` and no ``@REVISION`` the tag
  ``v<version>`` is used (``acciturn publish`` creates one per release version).

Retries: ``$ACCITURN_RETRIES`` (default 4) per mirror, back-off from ``$ACCITURN_BACKOFF``
seconds (default 0.5), doubling.

Cache (``$ACCITURN_CACHE``, default the user cache directory)::

    blobs/<sha256[:2]>/<sha256>      every file, keyed by its content hash from the manifest
    manifests/<key>/manifest.json    the last manifest fetched for a source (for offline use)
    partial/, locks/                 in-flight downloads and their file locks

Each file is hashed while it downloads and moved into ``blobs/`` (atomic rename) only when
its sha256 matches the manifest; a mismatch deletes the partial file and raises
:class:`ChecksumError` naming the file and both hashes. Interrupted transfers resume with HTTP
``Range`` from the partial file; transient errors are retried with exponential back-off
before the next mirror is tried; a file lock keeps two processes from fetching the same blob.
``ACCITURN_OFFLINE=1`` or ``HF_HUB_OFFLINE=1``: nothing is fetched, the cache must hold
everything, and errors name what is missing.
"""

from __future__ import annotations

import hashlib
import http.client
import io
import os
import shutil
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import List, Optional, Sequence, Union

from filelock import FileLock
from tqdm import tqdm

from .format import INDEX, MANIFEST, VIDEOS
from .loader import ReleaseError, open_release
from .writer import file_hash, write_atomic

CHUNK = 1 << 20
_TRUE = {"1", "true", "yes", "on"}


def _retries() -> int:
    """Retries per mirror on transient errors (``$ACCITURN_RETRIES``, default 4)."""
    return int(os.environ.get("ACCITURN_RETRIES", 4))


def _backoff_s() -> float:
    """First back-off delay in seconds, doubled per retry (``$ACCITURN_BACKOFF``, default 0.5)."""
    return float(os.environ.get("ACCITURN_BACKOFF", 0.5))


class DownloadError(ReleaseError):
    """A file could not be fetched from any mirror."""


class ChecksumError(DownloadError):
    """A fetched file does not match the sha256 in the manifest."""


def cache_dir() -> Path:
    """``$ACCITURN_CACHE``, else the platform's user cache directory for acciturn-data."""
    env = os.environ.get("ACCITURN_CACHE")
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("acciturn-data"))


def is_offline() -> bool:
    """True when ``ACCITURN_OFFLINE`` or ``HF_HUB_OFFLINE`` is set to a true value."""
    return any(os.environ.get(k, "").strip().lower() in _TRUE for k in ("ACCITURN_OFFLINE", "HF_HUB_OFFLINE"))


def blob_path(sha256: str) -> Path:
    return cache_dir() / "blobs" / sha256[:2] / sha256


def _transient(exc: BaseException) -> bool:
    if isinstance(exc, urllib.error.HTTPError):
        return exc.code >= 500 or exc.code in (408, 429)
    return isinstance(exc, (urllib.error.URLError, http.client.HTTPException, ConnectionError, TimeoutError, OSError))


def _write_all(f: "io.RawIOBase", data: memoryview) -> None:
    while data:
        data = data[f.write(data) or 0:]


def _http_get(url: str, partial: Path, bar: Optional[tqdm], timeout: float) -> "hashlib._Hash":
    """Fetch ``url`` into ``partial``, resuming from its current length with a Range request;
    returns the sha256 of the whole file. Raises on a cut transfer (the partial file stays)."""
    have = partial.stat().st_size if partial.exists() else 0
    h = file_hash(partial) if have else hashlib.sha256()
    request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        response = urllib.request.urlopen(request, timeout=timeout)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:  # nothing left to send: the partial file is complete
            return h
        raise
    with response:
        if have and response.status != 206:  # the server ignored Range: start over
            partial.unlink()
            h = hashlib.sha256()
            if bar is not None:
                bar.reset()
        expected = response.headers.get("Content-Length")
        got = 0
        view = memoryview(bytearray(CHUNK))  # one reused buffer: no allocation per chunk
        with open(partial, "ab", buffering=0) as f:
            while True:
                n = response.readinto(view)
                if not n:
                    break
                _write_all(f, view[:n])
                h.update(view[:n])
                got += n
                if bar is not None:
                    bar.update(n)
        if expected is not None and got < int(expected):
            raise http.client.IncompleteRead(b"", int(expected) - got)
    return h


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
) -> Path:
    """The cached blob for ``sha256``, downloading it from the first mirror that works.

    ``urls`` are alternative locations of the same file, tried in order; each gets
    ``retries`` retries on transient errors (back-off ``backoff_s · 2^k``). ``progress=None``
    shows a bar only on a terminal.
    """
    retries = _retries() if retries is None else retries
    backoff_s = _backoff_s() if backoff_s is None else backoff_s
    final = blob_path(sha256)
    if final.exists():
        return final
    if is_offline():
        raise DownloadError(f"offline: {name or sha256} (sha256 {sha256}) is not in the cache {cache_dir()}")
    root = cache_dir()
    for sub in ("partial", "locks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    final.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(root / "locks" / f"{sha256}.lock")):
        if final.exists():  # another process finished it while we waited
            return final
        partial = root / "partial" / f"{sha256}.partial"
        errors: List[str] = []
        for url in urls:
            for attempt in range(retries + 1):
                have = partial.stat().st_size if partial.exists() else 0
                bar = tqdm(total=size, initial=have, unit="B", unit_scale=True, desc=name or sha256[:12],
                           disable=None if progress is None else not progress, leave=False)
                try:
                    h = _http_get(url, partial, bar, timeout_s)
                except Exception as exc:  # noqa: BLE001 - classified below
                    errors.append(f"{url}: {type(exc).__name__}: {exc}")
                    if not _transient(exc) or attempt == retries:
                        break
                    time.sleep(backoff_s * 2**attempt)
                    continue
                finally:
                    bar.close()
                actual = h.hexdigest()
                if actual != sha256:
                    partial.unlink(missing_ok=True)
                    raise ChecksumError(f"{name or url}: sha256 mismatch: expected {sha256}, got {actual} (from {url}); "
                                        "the partial download was deleted")
                os.replace(partial, final)
                return final
        raise DownloadError(f"{name or sha256}: could not be fetched from any mirror:\n  " + "\n  ".join(errors))


def _store_verified(path: Path, sha256: str, name: str) -> Path:
    """Move an already-downloaded file into the blob store after checking its sha256."""
    actual = file_hash(path).hexdigest()
    if actual != sha256:
        path.unlink(missing_ok=True)
        raise ChecksumError(f"{name}: sha256 mismatch: expected {sha256}, got {actual}; the download was deleted")
    final = blob_path(sha256)
    final.parent.mkdir(parents=True, exist_ok=True)
    os.replace(path, final)
    return final


class RemoteFiles:
    """File access for a release behind mirrors or on the Hub (see the module docstring)."""

    def __init__(self, kind: str, bases: List[str], repo: Optional[str] = None, revision: Optional[str] = None) -> None:
        self.kind, self.bases, self.repo, self.revision = kind, bases, repo, revision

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
        key = hashlib.sha256(self.describe().encode() + b"\0" + "\n".join(self.bases).encode()).hexdigest()[:32]
        return cache_dir() / "manifests" / key / MANIFEST

    def manifest_bytes(self) -> bytes:
        cached = self._manifest_cache()
        if is_offline():
            if not cached.is_file():
                raise DownloadError(f"offline: no cached {MANIFEST} for {self.describe()} in {cache_dir()}")
            return cached.read_bytes()
        data = self._fetch_unhashed(MANIFEST)
        cached.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(cached, data)
        return data

    def _fetch_unhashed(self, rel: str) -> bytes:
        if self.kind == "hf":
            return Path(self._hf_download(rel)).read_bytes()
        errors = []
        for base in self.bases:
            for attempt in range(_retries() + 1):
                try:
                    with urllib.request.urlopen(f"{base}/{rel}", timeout=60) as r:
                        return r.read()
                except Exception as exc:  # noqa: BLE001
                    errors.append(f"{base}/{rel}: {type(exc).__name__}: {exc}")
                    if not _transient(exc) or attempt == _retries():
                        break
                    time.sleep(_backoff_s() * 2**attempt)
        raise DownloadError(f"{self.describe()}: cannot fetch {rel}:\n  " + "\n  ".join(errors))

    def _hf_download(self, rel: str, dest: Optional[Path] = None) -> str:
        from huggingface_hub import hf_hub_download

        local_dir = dest or (cache_dir() / "partial" / "hf" / hashlib.sha256(self.describe().encode()).hexdigest()[:16])
        try:
            return hf_hub_download(self.repo, rel, repo_type="dataset", revision=self.revision, local_dir=str(local_dir),
                                   endpoint=os.environ.get("HF_ENDPOINT") or None)
        except Exception as exc:  # the hub client raises many types; name the file in every case
            raise DownloadError(f"{self.describe()}: cannot fetch {rel}: {type(exc).__name__}: {exc}") from exc

    def fetch(self, rel: str, sha256: Optional[str] = None, size: Optional[int] = None) -> Path:
        if sha256 is None:
            raise DownloadError(f"{self.describe()}: {rel} has no checksum in the manifest")
        final = blob_path(sha256)
        if final.exists():
            return final
        if self.kind == "http":
            return fetch_urls([f"{b}/{rel}" for b in self.bases], sha256, size, name=f"{self.describe()}/{rel}")
        if is_offline():
            raise DownloadError(f"offline: {self.describe()}/{rel} (sha256 {sha256}) is not in the cache {cache_dir()}")
        (cache_dir() / "locks").mkdir(parents=True, exist_ok=True)
        with FileLock(str(cache_dir() / "locks" / f"{sha256}.lock")):
            if final.exists():
                return final
            tmp = cache_dir() / "partial" / "hf" / sha256
            path = Path(self._hf_download(rel, tmp))
            final = _store_verified(path, sha256, f"{self.describe()}/{rel}")
            shutil.rmtree(tmp, ignore_errors=True)
            return final


def download(
    source: Union[str, Sequence[str], None] = None,
    split: Union[None, str, Sequence[str]] = None,
    max_cali_err: Optional[float] = None,
    version: Optional[str] = None,
    *,
    categories: Optional[Sequence[str]] = None,
    video_ids: Optional[Sequence[str]] = None,
    dest: Optional["str | os.PathLike"] = None,
) -> Path:
    """Fetch the manifest and index of a release, then only the shards the filter needs.

    Returns a local release directory (default ``<cache>/releases/<name>/<version>``) whose
    files link into the blob cache; ``load(source=<that directory>, ...)`` with the same or a
    narrower filter then reads it without the network.
    """
    release = open_release(source, version=version)
    rows = release.select(split=split, max_cali_err=max_cali_err, categories=categories, video_ids=video_ids)
    shards = sorted(set(rows.column("shard").to_pylist()))
    out = Path(dest) if dest is not None else cache_dir() / "releases" / release.name / release.version
    out.mkdir(parents=True, exist_ok=True)
    for rel in tqdm([INDEX, VIDEOS] + shards, desc=f"{release.name} {release.version}", unit="file", disable=None):
        target = out / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        blob = release.fetch(rel)
        if target.is_symlink() or target.exists():
            target.unlink()
        os.symlink(os.path.abspath(blob), target)
    write_atomic(out / MANIFEST, release.manifest_raw)
    return out

