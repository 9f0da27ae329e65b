"""A sample's fields without repeating work: what ``index.parquet`` holds is taken from it once,
as arrays; what only a sample's JSON record holds (``R_gt``, ``K``, ``bbox_xyxy``) is parsed from
the record the first time this process reads it and kept.

The index and the records are both covered by checksums (the index by the manifest, each record
by its sample's sha256, which is checked on every read), so a record read again is the same
record; the first read of each checks that the record and the index agree, field by field.
Memory: about 180 bytes per selected sample per process, touched only for samples read.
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


def matrix_column(column: Any) -> Tuple[np.ndarray, np.ndarray]:
    """A 3×3 matrix column of the index as ``(N, 3, 3)`` float64 (NaN where null) and its
    validity ``(N,)``; ragged cells (not 3×3) raise ``ValueError``."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(arr)
    valid = np.asarray(arr.is_valid().to_numpy(zero_copy_only=False), dtype=bool) if n else np.zeros(0, bool)
    out = np.full((n, 3, 3), np.nan)
    if valid.any():
        dense = arr.filter(pa.array(valid))
        flat = dense.flatten().flatten() if pa.types.is_fixed_size_list(arr.type) else None
        if flat is not None and len(flat) == 9 * int(valid.sum()) and flat.null_count == 0:
            out[valid] = flat.to_numpy(zero_copy_only=False).reshape(-1, 3, 3)
        else:
            out[valid] = np.stack([np.asarray(m, dtype=np.float64).reshape(3, 3) for m in dense.to_pylist()])
    return out, valid


class SampleFields:
    """Per-position fields of a selection: index columns as arrays, record-only fields as parsed."""

    def __init__(self, rows: pa.Table) -> None:
        n = rows.num_rows
        self.matrices = {name: matrix_column(rows[name]) for name in INDEX_MATRICES}
        self.numbers: Dict[str, List[Optional[float]]] = {name: rows[name].to_pylist() for name in INDEX_NUMBERS}
        self.text: Dict[str, List[Any]] = {name: rows[name].to_pylist() for name in INDEX_TEXT}
        self.parsed = bytearray(n)
        # filled as records are first read (np.empty: pages are committed only when written)
        self.record_matrices = {name: np.empty((n, 3, 3)) for name in RECORD_MATRICES}
        self.record_has = {name: np.zeros(n, dtype=bool) for name in (*RECORD_MATRICES, "bbox_xyxy")}
        self.bbox = np.empty((n, 4))

    def disagreement(self, i: int, record: Dict[str, Any]) -> Optional[str]:
        """The first field on which ``record`` (sample ``i``'s JSON) and the index differ, or None."""
        for name in INDEX_TEXT:
            if record.get(name) != self.text[name][i]:
                return name
        for name in INDEX_NUMBERS:
            a, b = record.get(name), self.numbers[name][i]
            if (a is None) != (b is None) or (a is not None and float(a) != float(b)):
                return name
        for name in INDEX_MATRICES:
            values, valid = self.matrices[name]
            a = record.get(name)
            if (a is None) == bool(valid[i]) or (a is not None and not np.array_equal(np.asarray(a, dtype=np.float64),
                                                                                     values[i])):
                return name
        return None

    def keep(self, i: int, record: Dict[str, Any]) -> None:
        """Keep the record-only fields of sample ``i`` (after its record was checked)."""
        for name in RECORD_MATRICES:
            if record.get(name) is not None:
                self.record_matrices[name][i] = np.asarray(record[name], dtype=np.float64).reshape(3, 3)
                self.record_has[name][i] = True
        if record.get("bbox_xyxy") is not None:
            self.bbox[i] = np.asarray(record["bbox_xyxy"], dtype=np.float64).reshape(4)
            self.record_has["bbox_xyxy"][i] = True
        self.parsed[i] = 1

    def fields(self, i: int) -> Dict[str, Any]:
        """Sample ``i``'s fields other than key, image and mask (fresh arrays: callers may modify them)."""
        out: Dict[str, Any] = {name: self.text[name][i] for name in INDEX_TEXT}
        for name in INDEX_MATRICES:
            values, valid = self.matrices[name]
            out[name] = values[i].copy() if valid[i] else None
        for name in RECORD_MATRICES:
            out[name] = self.record_matrices[name][i].copy() if self.record_has[name][i] else None
        out.update((name, self.numbers[name][i]) for name in INDEX_NUMBERS)
        out["bbox_xyxy"] = self.bbox[i].tolist() if self.record_has["bbox_xyxy"][i] else None
        return out
