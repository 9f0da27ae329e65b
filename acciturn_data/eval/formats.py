"""Prediction and ground-truth files: JSONL or CSV, one row per ``image_id``.

A row gives one rotation as ``R`` (3×3 row-major; CSV columns ``r00..r22``), ``quat``
(w, x, y, z; CSV ``qw, qx, qy, qz``) or ``azimuth, elevation, inplane``; ``unit`` (``deg`` |
``rad``) and ``convention`` (``acciturn`` | ``pascal3d``) per row or as file-level defaults.
See ``schemas/prediction.v1.schema.json`` and docs/benchmark.md.

Reading: the file must be a regular file (a FIFO or a device is refused, never waited on);
JSONL lines end at ``\n`` only (U+2028 and other Unicode line breaks are text inside strings);
CSV follows :mod:`csv` (quoted cells may hold line breaks; a cell longer than
``csv.field_size_limit()`` is a problem of its line). Every problem names its line, and values
echoed into a message are cut to :data:`ECHO_CHARS` characters, so a message stays one short
line whatever the file holds.

Every rotation is converted to the acciturn convention (camera-from-object, OpenCV axes):
``R`` / ``quat`` in the ``pascal3d`` convention are in PASCAL3D+ camera axes and are mapped by
``diag(1, -1, -1) @ R``; Euler angles mean the PASCAL3D+ viewpoint in both conventions.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Container, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from .. import so3
from ..errors import AcciturnError, MissingDataError
from ..hashing import sha256_bytes
from ..schema import schema_errors

_FLIP_YZ = np.diag([1.0, -1.0, -1.0])
R_COLUMNS = [f"r{i}{j}" for i in range(3) for j in range(3)]
QUAT_COLUMNS = ["qw", "qx", "qy", "qz"]
EULER = ("azimuth", "elevation", "inplane")
ECHO_CHARS = 80  # longest value from a file echoed into a message
PROBLEM_CHARS = 400  # longest single problem message


def echo(value: Any, limit: int = ECHO_CHARS) -> str:
    """``value`` as shown in a message: a string as it is when short and printable, otherwise its
    ``repr``; cut to ``limit`` characters with the full length said."""
    text = value if isinstance(value, str) and value.isprintable() else repr(value)
    if len(text) <= limit:
        return text
    return f"{text[: limit - 20]}... ({len(text)} characters)"


def _one_line(problem: str) -> str:
    """A problem as one line (line breaks as spaces) of at most :data:`PROBLEM_CHARS` characters."""
    text = problem if problem.isprintable() else " ".join(problem.split())
    return text if len(text) <= PROBLEM_CHARS else f"{text[: PROBLEM_CHARS - 20]}... ({len(text)} characters)"


class PredictionFormatError(AcciturnError, ValueError):
    """A prediction or ground-truth file has problems; ``problems`` lists every one (the
    message lists up to 200, one per line; ``cli_message`` is one line with the first three)."""

    def __init__(self, path: str, problems: List[str]) -> None:
        problems = [_one_line(p) for p in problems]
        self.path, self.problems = path, problems
        shown = "\n  ".join(problems[:200])
        more = f"\n  ... and {len(problems) - 200} more" if len(problems) > 200 else ""
        super().__init__(f"{path}: {len(problems)} problem(s):\n  {shown}{more}")
        rest = f" and {len(problems) - 3} more (--debug lists them all)" if len(problems) > 3 else ""
        self.cli_message = f"{path}: {len(problems)} problem(s): " + "; ".join(problems[:3]) + rest


@dataclass
class RotationTable:
    """Rotations by id, converted to the acciturn convention. ``R``: ``(N, 3, 3)``."""

    ids: List[str]
    R: np.ndarray
    scores: List[Optional[float]]
    path: str
    sha256: str

    def lookup(self, ids: Sequence[str]) -> np.ndarray:
        pos = {k: i for i, k in enumerate(self.ids)}
        return self.R[[pos[k] for k in ids]]


class _DuplicateKey(ValueError):
    pass


def _no_duplicate_keys(pairs: List[Tuple[str, Any]]) -> Dict[str, Any]:
    seen: Dict[str, Any] = {}
    for key, value in pairs:
        if key in seen:
            raise _DuplicateKey(key)
        seen[key] = value
    return seen


def _rows_jsonl(text: str) -> Iterable[Tuple[int, Any, Optional[str]]]:
    for n, line in enumerate(text.split("\n"), 1):  # not splitlines: U+2028 and the like may be inside strings
        if not line.strip():
            continue
        try:
            yield n, json.loads(line, object_pairs_hook=_no_duplicate_keys), None
        except _DuplicateKey as exc:
            yield n, None, f"line {n}: key {echo(exc.args[0])!r} appears twice (which one is meant is ambiguous)"
        except json.JSONDecodeError as exc:
            yield n, None, f"line {n}: not valid JSON ({exc.msg})"
        except RecursionError:
            yield n, None, f"line {n}: nested too deeply"
        except ValueError as exc:  # e.g. an integer of more digits than Python converts
            yield n, None, f"line {n}: not valid JSON ({echo(str(exc), 160)})"


def _number(cell: str) -> Any:
    try:
        return float(cell)
    except ValueError:
        return cell  # left for the schema check to report


def _csv_lines(reader: Any) -> Iterable[Tuple[int, Optional[List[str]], Optional[str]]]:
    """``(line, cells, None)`` per CSV record, or ``(line, None, problem)`` for one that
    :mod:`csv` refuses (the reader goes on with the next line)."""
    while True:
        try:
            values = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            yield reader.line_num, None, f"line {reader.line_num}: not valid CSV ({exc})"
            continue
        yield reader.line_num, values, None


def _rows_csv(text: str) -> Iterable[Tuple[int, Any, Optional[str]]]:
    reader = csv.reader(io.StringIO(text, newline=""))
    records = _csv_lines(reader)
    n, first, problem = next(records, (1, [], None))
    if problem:
        yield n, None, problem
        return
    header = [h.strip() for h in first or []]
    known = {"image_id", "unit", "convention", "score", *R_COLUMNS, *QUAT_COLUMNS, *EULER}
    unknown = [c for c in header if c not in known]
    repeated = sorted({c for c in header if header.count(c) > 1})
    if unknown or repeated or "image_id" not in header:
        why = (f"has unknown columns {echo(unknown, 200)}" if unknown else
               f"repeats column(s) {echo(repeated, 200)}" if repeated else "lacks image_id")
        yield 1, None, f"line 1: header {echo(header, 200)} {why}"
        return
    for n, values, problem in records:
        if problem or values is None:
            yield n, None, problem
            continue
        if not any(v.strip() for v in values):
            continue
        if len(values) != len(header):
            yield n, None, f"line {n}: {len(values)} cells, the header has {len(header)}"
            continue
        cells = {k: v.strip() for k, v in zip(header, values)}
        row: Dict[str, Any] = {"image_id": cells.get("image_id", "")}
        for key in ("unit", "convention"):
            if cells.get(key):
                row[key] = cells[key]
        if cells.get("score"):
            row["score"] = _number(cells["score"])
        r = [cells.get(c, "") for c in R_COLUMNS]
        q = [cells.get(c, "") for c in QUAT_COLUMNS]
        if any(r):
            vals = [_number(v) if v else None for v in r]
            row["R"] = [vals[0:3], vals[3:6], vals[6:9]]
        if any(q):
            row["quat"] = [_number(v) if v else None for v in q]
        for key in EULER:
            if cells.get(key):
                row[key] = _number(cells[key])
        yield n, row, None


def _finite(x: Any) -> bool:
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    return isinstance(x, (int, float)) and math.isfinite(x)


def read_rotations(
    path: "str | Path",
    *,
    default_unit: str = "deg",
    default_convention: str = "acciturn",
    expected_ids: Optional[Container[str]] = None,
    required_ids: Optional[Iterable[str]] = None,
    orthonormal_tol: float = 1e-3,
) -> RotationTable:
    """Read and validate a prediction or ground-truth file; raise :class:`PredictionFormatError`
    listing every problem (bad rows, duplicate / unknown / missing ids, NaN or inf,
    non-orthonormal matrices, angles out of range for their unit).

    ``expected_ids``: a container of the ids the benchmark knows (others are "unknown"); ``required_ids``: ids
    that must be present (absent ones are "missing"). ``orthonormal_tol`` bounds
    ``max |RᵀR - I|`` and ``|det R - 1|``.
    """
    path = Path(path)
    data = _read_regular_file(path)
    text = data.decode("utf-8-sig", errors="replace")
    table = _Collected()
    for n, row, error in (_rows_csv(text) if path.suffix.lower() == ".csv" else _rows_jsonl(text)):
        try:
            problem = error or table.add(n, row, default_unit, default_convention, orthonormal_tol)
        except RecursionError:
            problem = f"line {n}: nested too deeply"
        if problem:
            table.problems.append(problem)
    table.problems += table.euler_unit_problems() + table.id_problems(expected_ids, required_ids)
    if not table.ids and not table.problems:
        table.problems.append("no rows")
    if table.problems:
        raise PredictionFormatError(str(path), table.problems)
    return RotationTable(table.ids, np.stack(table.mats), table.scores, str(path), sha256_bytes(data))


# ---------------------------------------------------------------------------------------------
# the steps of read_rotations

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


def _read_regular_file(path: Path) -> bytes:
    """The bytes of ``path``; anything but a regular file is refused without waiting on it
    (opened non-blocking, so a FIFO with no writer does not hang)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise MissingDataError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise PredictionFormatError(str(path), ["is a folder, not a file of rows"]) from None
    with open(fd, "rb") as f:
        mode = os.fstat(f.fileno()).st_mode
        if not stat.S_ISREG(mode):
            kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
            raise PredictionFormatError(str(path), [f"is {kind}, not a regular file of rows"])
        return f.read()



@dataclass
class _Collected:
    """What reading a file collects: the accepted rows' ids, rotations (acciturn convention) and
    scores, the line each id first appears on, every problem so far, and the Euler rows in
    degrees (how many, how many without a ``unit``, their largest absolute angle)."""

    ids: List[str] = field(default_factory=list)
    mats: List[np.ndarray] = field(default_factory=list)
    scores: List[Optional[float]] = field(default_factory=list)
    first_line: Dict[str, int] = field(default_factory=dict)
    problems: List[str] = field(default_factory=list)
    euler_rows_deg: int = 0
    euler_rows_implicit: int = 0
    euler_abs_max: float = 0.0

    def add(self, n: int, row: Any, default_unit: str, default_convention: str, orthonormal_tol: float) -> Optional[str]:
        """Take the row on line ``n``, or return its problem (an id with a bad rotation still
        counts as given: a later row with it is a duplicate)."""
        image_id = row.get("image_id") if isinstance(row, dict) else None
        where = f"line {n}" + (f" (image_id {echo(image_id)})" if image_id else "")
        problem = _row_problem(row, where) or self._duplicate(image_id, where)
        if problem:
            return problem
        self.first_line[image_id] = n
        unit = row.get("unit", default_unit)
        R, problem = _rotation(row, where, unit, row.get("convention", default_convention), orthonormal_tol)
        if problem:
            return problem
        if "R" not in row and "quat" not in row and unit == "deg":  # Euler angles in degrees
            self.euler_rows_deg += 1
            self.euler_rows_implicit += "unit" not in row  # a row stating "unit": "deg" is taken at its word
            self.euler_abs_max = max(self.euler_abs_max, *(abs(float(row[k])) for k in EULER))
        self.ids.append(image_id)
        self.mats.append(R)
        self.scores.append(row.get("score"))
        return None

    def _duplicate(self, image_id: Optional[str], where: str) -> Optional[str]:
        if image_id in self.first_line:
            return f"{where}: duplicate image_id (first on line {self.first_line[image_id]})"
        return None

    def euler_unit_problems(self) -> List[str]:
        """Euler rows taken as degrees that all lie within ±π: probably radians."""
        if self.euler_rows_implicit and self.euler_abs_max <= math.pi + 1e-9:
            return [f"all {self.euler_rows_deg} Euler row(s) in degrees lie within ±{math.pi:.4f}: radians given with unit deg? "
                    '(give unit rad; rows that really are small angles in degrees may say "unit": "deg")']
        return []

    def id_problems(self, expected_ids: Optional[Container[str]], required_ids: Optional[Iterable[str]]) -> List[str]:
        """Accepted ids the benchmark does not know, then the required ids no row gives."""
        problems = []
        if expected_ids is not None:
            for k in self.ids:
                if k not in expected_ids:
                    problems.append(f"line {self.first_line[k]} (image_id {echo(k)}): unknown image_id for this benchmark")
        if required_ids is not None:
            missing = [k for k in required_ids if k not in self.first_line]
            if missing:
                shown = ", ".join(missing[:20]) + (f", ... ({len(missing)} in all)" if len(missing) > 20 else "")
                problems.append(f"missing predictions for {len(missing)} image_id(s): {shown}")
        return problems


def _row_problem(row: Any, where: str) -> Optional[str]:
    """A row's non-finite numbers or schema errors (one message), or None."""
    if not _finite([v for k, v in row.items() if k in ("R", "quat", *EULER)] if isinstance(row, dict) else []):
        return f"{where}: NaN, inf or missing number in the rotation"
    errs = schema_errors("prediction", row)
    if not errs:
        return None
    if isinstance(row, dict) and sum(k in row for k in ("R", "quat", "azimuth")) != 1:
        errs = ["give exactly one of R, quat, or azimuth+elevation+inplane"] + [e for e in errs if "oneOf" not in e and "valid under" not in e]
    return f"{where}: " + "; ".join(errs)


def _rotation(row: Dict[str, Any], where: str, unit: str, convention: str,
              orthonormal_tol: float) -> Tuple[Optional[np.ndarray], Optional[str]]:
    """``(R, None)``: the row's rotation in the acciturn convention, or ``(None, problem)``.
    Euler angles mean the PASCAL3D+ viewpoint in both conventions."""
    if "R" in row:
        R, problem = _from_matrix(row["R"], where, orthonormal_tol)
    elif "quat" in row:
        R, problem = _from_quat(row["quat"], where)
    else:
        return _from_euler(*(float(row[k]) for k in EULER), where=where, unit=unit)
    if R is not None and convention == "pascal3d":
        R = _FLIP_YZ @ R
    return R, problem


def _from_matrix(rows: Any, where: str, orthonormal_tol: float) -> Tuple[Optional[np.ndarray], Optional[str]]:
    R = np.asarray(rows, dtype=np.float64)
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if dev > orthonormal_tol or abs(det - 1) > orthonormal_tol:
        return None, f"{where}: R is not a rotation (max |RᵀR - I| = {dev:.3g}, det = {det:.4g}; tolerance {orthonormal_tol})"
    return so3.project_to_so3(R), None


def _from_quat(quat: Any, where: str) -> Tuple[Optional[np.ndarray], Optional[str]]:
    q = np.asarray(quat, dtype=np.float64)
    if np.linalg.norm(q) < 1e-6:
        return None, f"{where}: zero quaternion"
    return so3.matrix_from_quat(q), None


def _from_euler(a: float, e: float, t: float, *, where: str, unit: str) -> Tuple[Optional[np.ndarray], Optional[str]]:
    """Azimuth, elevation, in-plane angle in ``unit``, range-checked (±360° azimuth and in-plane, ±90° elevation)."""
    limit_e = 90.0 if unit == "deg" else math.pi / 2
    limit = 360.0 if unit == "deg" else 2 * math.pi
    bad = [f"{k} {v:g}" for k, v in (("azimuth", a), ("inplane", t)) if abs(v) > limit + 1e-6]
    if abs(e) > limit_e + 1e-6:
        bad.append(f"elevation {e:g}")
    if bad:
        hint = " (degrees given with unit rad?)" if unit == "rad" else ""
        return None, f"{where}: {', '.join(bad)} out of range for unit {unit}{hint}"
    return so3.euler_to_matrix(a, e, t, degrees=unit == "deg"), None


def write_rotations(path: "str | Path", ids: Sequence[str], R: np.ndarray) -> Path:
    """Write rotations (acciturn convention) as JSONL rows ``{"image_id", "R", "convention"}``."""
    from ..atomic import write_atomic

    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    rows = [json.dumps({"image_id": image_id, "R": M.tolist(), "convention": "acciturn"}) + "\n" for image_id, M in zip(ids, R)]
    return write_atomic(Path(path), "".join(rows))
