"""sha256 for the whole project: of bytes, of a file, and as a resumable hash object.

Every checksum in a release (manifest ``files``, index ``sample_sha256``, downloads, configs)
is the lowercase hex sha256 of the exact bytes.
"""

from __future__ import annotations

import hashlib
import os
from typing import Union

PathLike = Union[str, "os.PathLike[str]"]


def sha256_bytes(data: "bytes | bytearray | memoryview") -> str:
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


def seed_from_text(text: str) -> int:
    """A 64-bit integer seed from ``text`` (its sha256), stable across processes and runs
    (Python's ``hash`` of a string is not)."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little")
