"""Output paths: what a writing command may write or replace, and the atomic release swap.

Every command that writes (build, demo, calibrate, download, publish staging, train, eval,
predict, experiment) decides with :func:`check_output` whether its output path may be
written: a missing path or an empty folder may; an existing one is replaced only when it holds
our output (a release whose manifest lists every file in it, a report, a run, ...) and the
caller asked (``overwrite``); an output equal to, inside or above an input is refused. Nothing
here writes release content; the release writer and the downloader both use it.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence

from .atomic import read_json_dict
from .errors import AcciturnError
from .format import MANIFEST, STAGING_FILES, is_within

PARTIAL_MARKER = ".acciturn-partial"  # inside a ``<release>.partial`` folder while it is written
REPORT_FILES = ("report.json", "report.md", "per_image.csv", "error_cdf.png", "error_vs_azimuth.png", "predictions.jsonl")


class OutputError(AcciturnError, FileExistsError):
    """An output path that may not be written; the message is one line naming the path."""


def _files_under(folder: Path) -> List[str]:
    """Relative POSIX paths of every non-directory entry under ``folder`` (symlinks not followed)."""
    out = []
    for root, dirs, files in os.walk(folder, followlinks=False):
        rel = Path(root).relative_to(folder)
        out += [(rel / d).as_posix() for d in dirs if (Path(root) / d).is_symlink()]
        out += [(rel / f).as_posix() for f in files]
    return sorted(out)


def release_problem(folder: "str | os.PathLike", extra: Sequence[str] = ()) -> Optional[str]:
    """``None`` when ``folder`` is a release this library wrote (an acciturn ``manifest.json``
    and no file the manifest does not list, besides the names in ``extra``); otherwise why not."""
    folder = Path(folder)
    manifest = read_json_dict(folder / MANIFEST)
    if manifest is None or manifest.get("format") != "acciturn-data":
        return "is not an acciturn release (no acciturn manifest.json)"
    listed = {e.get("path") for e in manifest.get("files", []) if isinstance(e, dict)} | {MANIFEST, *extra}
    unlisted = [p for p in _files_under(folder) if p not in listed]
    if unlisted:
        return f"holds {len(unlisted)} file(s) its manifest does not list (e.g. {unlisted[0]})"
    return None


def _partial_problem(folder: Path) -> Optional[str]:
    if (folder / PARTIAL_MARKER).is_file() or release_problem(folder) is None:
        return None
    return "is not an unfinished release written by acciturn"


def _staging_problem(folder: Path) -> Optional[str]:
    return release_problem(folder, STAGING_FILES)


def _report_problem(folder: Path) -> Optional[str]:
    names = _files_under(folder)
    unknown = [n for n in names if n not in REPORT_FILES]
    if unknown:
        return f"is not an acciturn report folder (it holds {unknown[0]})"
    report = read_json_dict(folder / "report.json")
    if report is not None and {"benchmark", "metrics", "library_version"} <= set(report):
        return None
    if names == ["predictions.jsonl"] and _predictions_problem(folder / "predictions.jsonl") is None:
        return None
    return "is not an acciturn report folder (no acciturn report.json)"


def _run_problem(folder: Path) -> Optional[str]:
    config = read_json_dict(folder / "config.json")
    if config is not None and {"stage", "release"} <= set(config):
        return None
    return "is not an acciturn training run (no config.json written by acciturn train)"


def _predictions_problem(path: Path) -> Optional[str]:
    if not path.is_file():
        return "is not a file"
    try:
        with open(path, encoding="utf-8") as f:
            first = json.loads(f.readline())
    except (OSError, ValueError):
        first = None
    if isinstance(first, dict) and {"image_id", "R", "convention"} <= set(first):
        return None
    return "is not a prediction file written by acciturn"


OWNERS: Dict[str, Any] = {
    "release": release_problem,
    "partial": _partial_problem,
    "staging": _staging_problem,
    "report": _report_problem,
    "run": _run_problem,
    "predictions": _predictions_problem,
}
KIND_WORDS = {"release": "a release", "partial": "an unfinished release", "staging": "a publish staging folder",
              "report": "an evaluation report", "run": "a training run", "predictions": "predictions",
              "work": "a build work folder", "demo": "demo output"}


def check_output(
    path: "str | os.PathLike",
    kind: str,
    *,
    overwrite: bool = False,
    inputs: Iterable["str | os.PathLike"] = (),
    resume: bool = False,
    owner: Optional[Any] = None,
) -> Path:
    """Decide whether the output ``path`` may be written; return it or raise :class:`OutputError`.

    ``path`` may be written when it does not exist or is an empty folder. An existing one may be
    replaced only when it holds our output of ``kind`` (``OWNERS[kind]``, or ``owner``: a function
    of the path returning ``None`` when it is ours, else the reason) *and* ``overwrite`` is set;
    with ``resume`` our output is reused as it is (a training run goes on). A path equal to,
    inside or above any of ``inputs`` is refused, as is a symbolic link. Every refusal is one
    line naming the path and the flag (``--overwrite`` on the command line, ``overwrite=True``
    in Python).
    """
    path = Path(path)
    here = path.resolve()
    for inp in inputs:
        if inp is None:
            continue
        there = Path(inp).resolve()
        if is_within(here, there) or is_within(there, here):
            where = "is" if here == there else ("is inside" if is_within(here, there) else "contains")
            raise OutputError(f"{path}: output {where} the input {inp}; choose an output outside the inputs")
    if path.is_symlink():
        raise OutputError(f"{path}: is a symbolic link; give the real path as the output")
    if not path.exists():
        return path
    if path.is_dir() and kind != "predictions" and not any(path.iterdir()):
        return path
    check = owner or OWNERS[kind]
    problem = check(path)
    if problem:
        raise OutputError(f"{path}: {problem}; refusing to replace it (choose another output or move it away)")
    if resume:
        return path
    if not overwrite:
        raise OutputError(f"{path}: already holds {KIND_WORDS.get(kind, kind)}; pass --overwrite (overwrite=True in Python) "
                          "to replace it")
    return path


def remove_ours(folder: Path, marker: str = PARTIAL_MARKER) -> None:
    """Delete ``folder`` (already recognised as ours), writing ``marker`` into it first and
    deleting the marker last, so a folder killed half-way is still recognisable as ours."""
    folder = Path(folder)
    if not folder.exists():
        return
    (folder / marker).touch()
    for entry in folder.iterdir():
        if entry.name == marker:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()
    (folder / marker).unlink()
    folder.rmdir()


_RENAME_EXCHANGE = 2  # linux/fs.h


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    at_fdcwd = -100
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def _old_name(out: Path) -> Path:
    """Where the fallback replacement parks the old release for a moment (a name no user picks,
    so that :func:`recover_release` never touches a user's own ``<name>.old`` backup)."""
    return out.with_name(f".{out.name}.replaced-by-acciturn")


def recover_release(out: "str | os.PathLike") -> None:
    """Finish a replacement killed between its two renames (where no atomic exchange exists):
    the old release is renamed back when ``out`` is missing, and leftovers that are ours go."""
    out = Path(out)
    old = _old_name(out)
    if old.exists() and _partial_problem(old) is None:
        if not out.exists():
            os.replace(old, out)
        else:
            remove_ours(old)


def replace_release(tmp: Path, out: Path) -> Path:
    """Move the finished release ``tmp`` to ``out``, replacing a release there. Atomic where
    the OS can exchange two directories (Linux): ``out`` is always a whole release, old or new.
    Elsewhere the old release is renamed to ``.<name>.replaced-by-acciturn`` first (put back by
    :func:`recover_release` if killed in between)."""
    (tmp / PARTIAL_MARKER).unlink(missing_ok=True)
    if not out.exists():
        os.replace(tmp, out)
        return out
    if _exchange(tmp, out):
        remove_ours(tmp)  # now the old release
        return out
    old = _old_name(out)
    os.replace(out, old)
    os.replace(tmp, out)
    remove_ours(old)
    return out
