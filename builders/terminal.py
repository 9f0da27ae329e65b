"""Terminal hygiene for long commands (``make demo``, ``acciturn experiment``): native log output
(pycolmap's glog lines, pybullet's banner, child processes) and Python warnings go to a log
file, while prints and progress bars stay on the terminal."""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from pathlib import Path
from typing import Iterator

LOG_HEADER = b"acciturn log: native output of a demo or experiment run\n"


@contextlib.contextmanager
def native_output_to(log: Path, append: bool = False) -> Iterator[None]:
    """Send file descriptors 1 and 2 (what native libraries and child processes print) and
    Python warnings to ``log``, while ``sys.stdout``/``sys.stderr`` (prints, progress bars) keep
    writing to the terminal. ``append`` keeps an earlier log of ours (a resumed run)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    term_out = os.fdopen(os.dup(saved[0]), "w", buffering=1)
    term_err = os.fdopen(os.dup(saved[1]), "w", buffering=1)
    if not (append and log_problem(log) is None):
        with open(log, "wb") as f:
            f.write(LOG_HEADER)
    log_fd = os.open(log, os.O_WRONLY | os.O_APPEND)
    old_streams, old_show = (sys.stdout, sys.stderr), warnings.showwarning
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    sys.stdout, sys.stderr = term_out, term_err

    def to_log(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
        os.write(log_fd, warnings.formatwarning(message, category, filename, lineno, line).encode())

    warnings.showwarning = to_log
    try:
        yield
    finally:
        term_out.flush()
        term_err.flush()
        sys.stdout, sys.stderr = old_streams
        warnings.showwarning = old_show
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, log_fd):
            os.close(fd)
        term_out.close()
        term_err.close()


def folder_size(path: Path) -> int:
    """Bytes of the regular files under ``path`` (links not followed)."""
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            p = Path(root) / name
            if not p.is_symlink():
                total += p.stat().st_size
    return total


def log_problem(path: Path) -> "str | None":
    """None when ``path`` is a log written by :func:`native_output_to` (it starts with
    ``LOG_HEADER``), else the reason."""
    if not path.is_file() or path.is_symlink():
        return "is not a file"
    with open(path, "rb") as f:
        head = f.read(len(LOG_HEADER))
    return None if head == LOG_HEADER else "was not written by acciturn"

