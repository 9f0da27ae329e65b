"""Atomic file writes and the small JSON helpers every writer shares.

A file written here is first written beside its destination (same folder, so the same file
system) and then renamed over it, so a reader (or a process killed mid-write) sees either
the old file or the whole new one, never a part.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO, Any, Callable, Dict, Optional, Union

PathLike = Union[str, "os.PathLike[str]"]


def _tmp_beside(path: Path) -> Path:
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


def write_atomic(path: PathLike, data: "bytes | str") -> Path:
    """Write ``data`` (str as UTF-8) to ``path`` atomically; returns ``path``."""
    return write_atomic_with(path, lambda f: f.write(data.encode("utf-8") if isinstance(data, str) else data))


def write_atomic_with(path: PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(f)`` on a binary file beside ``path`` and rename it over ``path``
    (e.g. ``write_atomic_with(p, lambda f: torch.save(obj, f))``); the temporary file is
    removed when ``write`` raises."""
    path = Path(path)
    tmp = _tmp_beside(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: PathLike, obj: Any, indent: Optional[int] = 1) -> Path:
    """``obj`` as JSON (``indent``) to ``path``, atomically."""
    return write_atomic(path, json.dumps(obj, indent=indent))


def read_json_dict(path: PathLike) -> Optional[Dict[str, Any]]:
    """The JSON object in ``path``; None when the file is missing, unreadable, not JSON or not
    an object (callers treat all of these as "not ours")."""
    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def canonical_json(obj: Any) -> bytes:
    """Sorted-key, compact, UTF-8 JSON: the form whose sha256 identifies a configuration."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()
