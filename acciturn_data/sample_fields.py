"""A sample's fields without repeating work: what ``index.parquet`` holds is taken from it once,
as arrays; what only a sample's JSON record holds (``R_gt``, ``K``, ``bbox_xyxy``) is parsed from
the record the first time this process reads it and kept.

The index and the records are both covered by checksums (the index by the manifest, each record
by its sample's sha256, which is checked on every read), so a record read again is the same
record; the first read of each checks that the record and the index agree, field by field.
Memory per selected sample and process: about 150 bytes for the index fields (arrays; split and
category as codes; the clip ids are the dataset's own list; measured on 200,000 rows) and 176
bytes reserved for the record-only fields, committed only for samples read.
Matrices are ``(3, 3)`` float64, camera-from-object (docs/conventions.md); angles in degrees.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import pyarrow as pa

# the fields of a sample that index.parquet carries, and those only the record carries
INDEX_MATRICES = ("R_sfm", "R_cali")
INDEX_NUMBERS = ("azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg")
INDEX_TEXT = ("video_id", "frame_index", "split", "category")
RECORD_MATRICES = ("R_gt", "K")


def _combined(column: Any) -> Any:
    return column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column


def number_column(column: Any) -> Tuple[np.ndarray, np.ndarray]:
    """A numeric column as float64 ``(N,)`` (NaN where null) and its validity ``(N,)``."""
    arr = _combined(column)
    valid = np.asarray(arr.is_valid().to_numpy(zero_copy_only=False), dtype=bool) if len(arr) else np.zeros(0, bool)
    values = np.asarray(arr.cast(pa.float64()).fill_null(np.nan).to_numpy(zero_copy_only=False), dtype=np.float64)
    return values, valid


def matrix_column(column: Any) -> Tuple[np.ndarray, np.ndarray]:
    """A 3×3 matrix column of the index as ``(N, 3, 3)`` float64 (NaN where null) and its
    validity ``(N,)``; cells that are not 3×3 numbers raise ``ValueError``."""
    arr = _combined(column)
    n = len(arr)
    valid = np.asarray(arr.is_valid().to_numpy(zero_copy_only=False), dtype=bool) if n else np.zeros(0, bool)
    out = np.full((n, 3, 3), np.nan)
    if valid.any():
        dense = arr.filter(pa.array(valid))
        nested = pa.types.is_fixed_size_list(arr.type) and pa.types.is_fixed_size_list(arr.type.value_type)
        flat = dense.flatten().flatten() if nested else None
        if flat is not None and len(flat) == 9 * int(valid.sum()) and flat.null_count == 0:
            out[valid] = flat.to_numpy(zero_copy_only=False).reshape(-1, 3, 3)
        else:
            try:
                out[valid] = np.stack([np.asarray(m, dtype=np.float64).reshape(3, 3) for m in dense.to_pylist()])
            except (TypeError, ValueError) as exc:
                raise ValueError(f"not 3x3 numbers ({exc})") from None
    return out, valid


ROTATION_TOL = 1e-3  # largest max |RᵀR - I| of a stored rotation (the writer's bound)


def rotation_problem(R: np.ndarray, tol: float = ROTATION_TOL) -> Optional[str]:
    """Why the 3×3 ``R`` is not a rotation ("holds NaN or inf", "is a reflection, ...", "is not
    a rotation (max |RᵀR - I| = ...)"), or None when it is one within ``tol``."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if not np.isfinite(R).all():
        return "holds NaN or inf"
    with np.errstate(all="ignore"):
        dev, det = float(np.abs(R.T @ R - np.eye(3)).max()), float(np.linalg.det(R))
    if det == 0:
        return "is singular, not a rotation (det = 0)"
    if not det > 0:
        return f"is a reflection, not a rotation (det = {det:.4g})"
    if not dev <= tol:
        return f"is not a rotation (max |RᵀR - I| = {dev:.3g}, tolerance {tol})"
    return None


def rotation_faults(R: np.ndarray, tol: float = ROTATION_TOL) -> np.ndarray:
    """For ``(N, 3, 3)`` matrices: True where :func:`rotation_problem` finds one (vectorised)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    finite = np.isfinite(R).all(axis=(1, 2))
    safe = np.where(finite[:, None, None], R, np.eye(3))
    with np.errstate(all="ignore"):
        dev = np.abs(np.swapaxes(safe, 1, 2) @ safe - np.eye(3)).max(axis=(1, 2)) if len(R) else np.zeros(0)
        det = np.linalg.det(safe) if len(R) else np.zeros(0)
    return ~finite | ~(det > 0) | ~(dev <= tol)


def same_number(a: Any, b: Optional[float]) -> bool:
    """``a`` (a record's number or None) equals ``b`` (the index's), NaN equal to NaN."""
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, bool) or not isinstance(a, (int, float)):
        return False
    return float(a) == b or (a != a and b != b)


class SampleFields:
    """Per-position fields of a selection: index columns as arrays, record-only fields as parsed."""

    def __init__(self, rows: pa.Table, video_ids: Optional[List[str]] = None) -> None:
        n = rows.num_rows
        self.matrices = {name: matrix_column(rows[name]) for name in INDEX_MATRICES}
        self.numbers = {name: number_column(rows[name]) for name in INDEX_NUMBERS}
        self.video_ids = video_ids if video_ids is not None else rows["video_id"].to_pylist()
        self.frame_index = np.asarray(rows["frame_index"].to_numpy(zero_copy_only=False), dtype=np.int64)
        self.codes = {}  # split and category: few distinct values, kept as codes into their values
        for name in ("split", "category"):
            encoded = _combined(rows[name]).dictionary_encode()
            self.codes[name] = (np.asarray(encoded.indices.fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int32),
                                encoded.dictionary.to_pylist() + [None])
        self.parsed = bytearray(n)
        # filled as records are first read (np.empty: pages are committed only when written)
        self.record_matrices = {name: np.empty((n, 3, 3)) for name in RECORD_MATRICES}
        self.record_has = {name: np.zeros(n, dtype=bool) for name in (*RECORD_MATRICES, "bbox_xyxy")}
        self.bbox = np.empty((n, 4))
        self.size = np.zeros((n, 2), dtype=np.int64)  # the record's image_width, image_height (0: not given)

    def disagreement(self, i: int, record: Dict[str, Any]) -> Optional[str]:
        """The first field on which ``record`` (sample ``i``'s JSON) and the index differ, or None."""
        mine = self._text(i)
        for name in INDEX_TEXT:
            if record.get(name) != mine[name] or isinstance(record.get(name), bool):
                return name
        for name in INDEX_NUMBERS:
            if not same_number(record.get(name), self._number(name, i)):
                return name
        for name in INDEX_MATRICES:
            values, valid = self.matrices[name]
            a = record.get(name)
            if (a is None) == bool(valid[i]) or (a is not None and not np.array_equal(
                    np.asarray(a, dtype=np.float64), values[i], equal_nan=True)):
                return name
        return None

    def rotation_problem(self, i: int) -> Optional[str]:
        """Why an index rotation of sample ``i`` is not a rotation (``"R_sfm is a reflection,
        ..."``), or None."""
        faults = self.__dict__.get("_faults")
        if faults is None:
            faults = self._faults = {name: rotation_faults(values) & valid
                                     for name, (values, valid) in self.matrices.items()}
        for name, bad in faults.items():
            if bad[i]:
                return f"{name} {rotation_problem(self.matrices[name][0][i])}"
        return None

    def image_size(self, i: int) -> Optional[Tuple[int, int]]:
        """(width, height) that sample ``i``'s record gives for its crop, once the record was
        kept; None when the record has no usable size."""
        w, h = self.size[i]
        return (int(w), int(h)) if w > 0 and h > 0 else None

    def _text(self, i: int) -> Dict[str, Any]:
        out: Dict[str, Any] = {"video_id": self.video_ids[i], "frame_index": int(self.frame_index[i])}
        for name, (codes, values) in self.codes.items():
            out[name] = values[codes[i]]
        return out

    def _number(self, name: str, i: int) -> Optional[float]:
        values, valid = self.numbers[name]
        return float(values[i]) if valid[i] else None

    def keep(self, i: int, record: Dict[str, Any]) -> None:
        """Keep the record-only fields of sample ``i`` (after its record was checked); a field
        that is not 3×3 (4 for the box) numbers raises ``ValueError`` naming it."""
        targets = [(n, self.record_matrices[n], (3, 3)) for n in RECORD_MATRICES] + [("bbox_xyxy", self.bbox, (4,))]
        for name, target, shape in targets:
            if record.get(name) is None:
                continue
            try:
                target[i] = np.asarray(record[name], dtype=np.float64).reshape(shape)
            except (TypeError, ValueError):
                raise ValueError(f"{name} is not {'x'.join(map(str, shape))} numbers") from None
            self.record_has[name][i] = True
        w, h = record.get("image_width"), record.get("image_height")
        if all(isinstance(v, int) and not isinstance(v, bool) and 0 < v < 1 << 31 for v in (w, h)):
            self.size[i] = (w, h)
        self.parsed[i] = 1

    def fields(self, i: int) -> Dict[str, Any]:
        """Sample ``i``'s fields other than key, image and mask (fresh arrays: callers may modify them)."""
        out = self._text(i)
        for name in INDEX_MATRICES:
            values, valid = self.matrices[name]
            out[name] = values[i].copy() if valid[i] else None
        for name in RECORD_MATRICES:
            out[name] = self.record_matrices[name][i].copy() if self.record_has[name][i] else None
        out.update((name, self._number(name, i)) for name in INDEX_NUMBERS)
        out["bbox_xyxy"] = self.bbox[i].tolist() if self.record_has["bbox_xyxy"][i] else None
        return out
