"""Every checksum of the project: sha256 (of bytes, of a file, as a resumable hash object) and
the fast per-sample checksum xxh3-128.

Two kinds, two jobs:

* **sha256** (lowercase hex of the exact bytes) names whole files and what must resist
  tampering: the manifest's ``files``, downloads and the cache, configs, the index's
  ``sample_sha256`` (which ``verify`` and ranged downloads check), seeds.
* **xxh3-128** (the ``xxhash`` package; 32 lowercase hex digits of the 128-bit digest, as
  ``xxhash.xxh3_128_hexdigest`` writes it, seed 0) is the index's ``sample_xxh3_128``: the
  loader checks it on every read to catch corruption (a flipped bit, a torn or truncated
  write) at about 1 µs per 29 KB sample against about 19 µs for sha256. It is not
  cryptographic: a crafted change can keep it, which is why ``verify`` and downloads check
  sha256 (:func:`sample_checksum_matches` falls back to it whenever the fast one disagrees).
"""

from __future__ import annotations

import hashlib
import os
from typing import Optional, Union

import xxhash

PathLike = Union[str, "os.PathLike[str]"]
Bytes = Union[bytes, bytearray, memoryview]


def sha256_bytes(data: Bytes) -> str:
    """Lowercase hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def new_sha256(data: bytes = b"") -> "hashlib._Hash":
    """A sha256 hash object (fed with ``data``), for hashing bytes as they arrive."""
    return hashlib.sha256(data)


def file_hash(path: PathLike, chunk: int = 1 << 20) -> "hashlib._Hash":
    """sha256 hash object over a file's bytes (callers may keep feeding it, e.g. to resume)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h


def sha256_file(path: PathLike) -> str:
    """Lowercase hex sha256 of a file's bytes."""
    return file_hash(path).hexdigest()


def xxh3_128_bytes(data: Bytes) -> str:
    """xxh3-128 of ``data`` (seed 0) as 32 lowercase hex digits: the index's ``sample_xxh3_128``."""
    return xxhash.xxh3_128_hexdigest(data)


def sample_checksum_matches(data: Bytes, sha256: str, xxh3_128: Optional[str]) -> bool:
    """Whether a sample's bytes are the ones its index row vouches for.

    With a fast checksum (``xxh3_128`` not None) a match is enough; a mismatch, or a row
    without one (releases before schema 1.3.0), is decided by ``sha256``: a stale fast checksum
    next to a matching sha256 does not refuse good bytes (``verify`` reports the stale one)."""
    if xxh3_128 is not None and xxhash.xxh3_128_hexdigest(data) == xxh3_128:
        return True
    return hashlib.sha256(data).hexdigest() == sha256


def seed_from_text(text: str) -> int:
    """A 64-bit integer seed from ``text`` (its sha256), stable across processes and runs
    (Python's ``hash`` of a string is not)."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little")
