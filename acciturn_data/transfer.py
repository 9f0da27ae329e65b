"""The policy every network transfer shares: limits and retries (from the environment), the
errors, the content-addressed cache and the offline switch.

Both the whole-file client (:mod:`acciturn_data.remote`) and the ranged reads
(:mod:`acciturn_data.ranged`) take these from here, and retry through one :class:`Retry`.
Environment: ``ACCITURN_RETRIES`` (retries per mirror, default 4), ``ACCITURN_BACKOFF`` (first
back-off in seconds, doubled per retry, default 0.5), ``ACCITURN_DEADLINE`` and
``ACCITURN_MIN_RATE`` (a transfer's total deadline), ``ACCITURN_MAX_MANIFEST_BYTES``,
``ACCITURN_MAX_FILE_BYTES``, ``ACCITURN_CACHE`` and ``ACCITURN_OFFLINE`` / ``HF_HUB_OFFLINE``.
The same limits hold for every source (mirrors, the Hub, a local release folder).
"""

from __future__ import annotations

import http.client
import os
import time
import urllib.error
from pathlib import Path
from typing import List, Optional

from .errors import ReleaseError

CHUNK = 1 << 20
_TRUE = {"1", "true", "yes", "on"}


def _env_number(name: str, default: float) -> float:
    return float(os.environ.get(name, default))


def retries() -> int:
    """Retries per mirror on transient errors (``$ACCITURN_RETRIES``, default 4)."""
    return int(os.environ.get("ACCITURN_RETRIES", 4))


def backoff_s() -> float:
    """First back-off delay in seconds, doubled per retry (``$ACCITURN_BACKOFF``, default 0.5)."""
    return _env_number("ACCITURN_BACKOFF", 0.5)


def transfer_deadline_s(size: Optional[int]) -> float:
    """Total seconds one transfer of ``size`` bytes may take: ``$ACCITURN_DEADLINE`` (default
    60) plus ``size / $ACCITURN_MIN_RATE`` (bytes/s, default 50000)."""
    return _env_number("ACCITURN_DEADLINE", 60.0) + (size or 0) / _env_number("ACCITURN_MIN_RATE", 50_000.0)


def max_manifest_bytes() -> int:
    """Largest ``manifest.json`` accepted from a mirror (``$ACCITURN_MAX_MANIFEST_BYTES``, default 16 MiB)."""
    return int(os.environ.get("ACCITURN_MAX_MANIFEST_BYTES", 16 << 20))


def max_file_bytes() -> int:
    """Largest shard (or other listed file besides the index and video tables, whose limit is
    ``ACCITURN_MAX_INDEX_BYTES``) a download accepts, in bytes, as the manifest lists it
    (``$ACCITURN_MAX_FILE_BYTES``, default 64 GiB); checked before any file is created."""
    return int(os.environ.get("ACCITURN_MAX_FILE_BYTES", 64 << 30))


def check_file_size(name: str, size: Optional[int]) -> None:
    """Raise :class:`TooLargeError` naming ``name`` when its listed ``size`` is beyond
    :func:`max_file_bytes` (or negative)."""
    if size is None:
        return
    if size < 0:
        raise TooLargeError(f"{name}: the manifest lists a negative size ({size} bytes)")
    if size > max_file_bytes():
        raise TooLargeError(f"{name} is {size} bytes, more than the limit of {max_file_bytes()} "
                            "(ACCITURN_MAX_FILE_BYTES)")


def summary(errors: List[str]) -> str:
    """The failures of one transfer as one line: repeats of the same message counted, not
    repeated, and the messages joined by ``; ``."""
    out: List[str] = []
    counts: List[int] = []
    for msg in errors:
        msg = " ".join(msg.split())
        if out and out[-1] == msg:
            counts[-1] += 1
        else:
            out.append(msg)
            counts.append(1)
    return "; ".join(m + (f" ({n} times)" if n > 1 else "") for m, n in zip(out, counts)) or "no mirror answered"


class DownloadError(ReleaseError):
    """A file could not be fetched from any mirror."""


class ChecksumError(DownloadError):
    """A fetched file does not match the sha256 in the manifest."""


class TransferLimitError(DownloadError):
    """A transfer ran past its deadline or sent more bytes than allowed (the mirror is left)."""


class DeadlineError(TransferLimitError):
    """A transfer ran past its total deadline (the partial file is kept, to be resumed)."""


class TooLargeError(TransferLimitError):
    """A server announced or sent more bytes than the file may have (the partial file is deleted)."""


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
    """Where the cache keeps the file whose content hash is ``sha256``."""
    return cache_dir() / "blobs" / sha256[:2] / sha256


def blob_ok(path: Path, size: Optional[int]) -> bool:
    """The cached blob exists and has the size the manifest lists (a cheap check; the bytes
    themselves are checked when read)."""
    try:
        return path.is_file() and (size is None or path.stat().st_size == size)
    except OSError:
        return False


def transient(exc: BaseException) -> bool:
    """A failure worth another try on the same mirror (network trouble, 5xx, 408, 429); never a
    broken limit."""
    if isinstance(exc, TransferLimitError):
        return False
    if isinstance(exc, urllib.error.HTTPError):
        return exc.code >= 500 or exc.code in (408, 429)
    code = getattr(getattr(exc, "response", None), "status_code", None)  # huggingface_hub's HTTP errors
    if isinstance(code, int):
        return code >= 500 or code in (408, 429)
    return isinstance(exc, (urllib.error.URLError, http.client.HTTPException, ConnectionError, TimeoutError, OSError))


class Retry:
    """Retries on one mirror: after a failure, :meth:`again` sleeps ``backoff_s · 2^k`` and returns
    True while the failure is transient and fewer than ``retries`` retries were made."""

    def __init__(self, retries_: Optional[int] = None, backoff: Optional[float] = None) -> None:
        self.retries = retries() if retries_ is None else retries_
        self.backoff_s = backoff_s() if backoff is None else backoff
        self.attempt = 0

    def again(self, exc: BaseException) -> bool:
        if not transient(exc) or self.attempt >= self.retries:
            return False
        time.sleep(self.backoff_s * 2**self.attempt)
        self.attempt += 1
        return True
