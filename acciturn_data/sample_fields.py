"""A sample's fields without repeating work: what ``index.parquet`` holds is taken from it once,
as arrays; what only a sample's JSON record holds (``R_gt``, ``K``, ``bbox_xyxy``) is parsed from
the record the first time this process reads it and kept.

The index and the records are both covered by checksums (the index by the manifest, each record
by its sample's checksum in the index, which is checked on every read), so a record read again
is the same record; the first read of each checks that the record and the index agree, field by field.
Memory per selected sample and process: about 150 bytes for the index fields (arrays; split and
category as codes; the clip ids are the dataset's own list; measured on 200,000 rows) and 176
bytes reserved for the record-only fields, committed only for samples read.
Matrices are ``(3, 3)`` float64, camera-from-object (docs/conventions.md); angles in degrees.

:func:`sample_features` describes each field of a sample as a typed :class:`Feature`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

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
        size = self._views()["size"]
        w, h = size[i, 0], size[i, 1]
        return (w, h) if w > 0 and h > 0 else None

    def image_sizes(self, positions: Sequence[int]) -> List[Optional[Tuple[int, int]]]:
        """:meth:`image_size` of each of ``positions`` (one array read for a run)."""
        return [(w, h) if w > 0 and h > 0 else None for w, h in self.size[positions].tolist()]

    def _views(self) -> Dict[str, Any]:
        """Memoryviews of the per-sample arrays, whose items index as Python numbers without a
        numpy scalar in between (the same memory; made on first use, never pickled)."""
        views = self.__dict__.get("_memoryviews")
        if views is None:
            views = {name: (memoryview(values), memoryview(valid)) for name, (values, valid) in self.numbers.items()}
            views.update((f"{name}_valid", memoryview(valid)) for name, (_, valid) in self.matrices.items())
            views.update((f"{name}_has", memoryview(has)) for name, has in self.record_has.items())
            views.update((f"{name}_codes", memoryview(codes)) for name, (codes, _) in self.codes.items())
            views["frame_index"] = memoryview(self.frame_index)
            views["size"] = memoryview(self.size)
            self._memoryviews = views
        return views

    def __getstate__(self) -> Dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_memoryviews", None)
        state.pop("_hot_tuple", None)
        return state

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

    def samples(self, positions: Sequence[int], keys: Sequence[str]) -> Iterator[Dict[str, Any]]:
        """The sample dicts of ``positions`` (a run read together, or one sample), one by one,
        their record fields already kept (:meth:`keep`): ``key`` from ``keys``, ``image`` and
        ``mask`` None (the reader sets them), then the fields in the order of :data:`FEATURES`.
        Called on every read. A generator, so that nothing here keeps a dict alive once it was
        handed out (a list of a run's dicts would keep every decoded image of the run).

        Matrices and boxes are fresh, so callers may modify them: for a run each matrix column
        is copied once (``take``: a new ``(k, 3, 3)`` array) and each sample gets a view of its
        own row; a single sample gets a copy of each of its rows. Writing into one sample's
        matrix changes neither another sample (the rows are disjoint) nor what is kept here,
        nor a later read (which copies anew); one copy per column and run replaces four copies
        per sample (a matrix kept by a caller keeps its run's ``(k, 3, 3)`` copy alive, 72
        bytes per sample of the run). Numbers and text are Python objects read through
        :meth:`_views`."""
        (matrices, bbox, has_sfm, has_cali, has_gt, has_k, vids, frame_index, split_codes, split_values,
         category_codes, category_values, azimuth, azimuth_ok, elevation, elevation_ok, inplane, inplane_ok,
         cali, cali_ok, has_bbox) = self._hot()
        if len(positions) == 1:  # ds[i]: copies of its rows (cheaper than an index array and takes)
            i = positions[0]
            sfm, cali_R, gt, k = [[column[i].copy()] for column in matrices]
            boxes = [bbox[i].tolist()]
        else:
            idx = np.array(positions, dtype=np.intp)
            sfm, cali_R, gt, k = [column.take(idx, axis=0) for column in matrices]
            boxes = bbox.take(idx, axis=0).tolist()
        for j, i in enumerate(positions):
            yield {"key": keys[i], "image": None, "mask": None,
                   "video_id": vids[i], "frame_index": frame_index[i],
                   "split": split_values[split_codes[i]], "category": category_values[category_codes[i]],
                   "R_sfm": sfm[j] if has_sfm[i] else None, "R_cali": cali_R[j] if has_cali[i] else None,
                   "R_gt": gt[j] if has_gt[i] else None, "K": k[j] if has_k[i] else None,
                   "azimuth_deg": azimuth[i] if azimuth_ok[i] else None,
                   "elevation_deg": elevation[i] if elevation_ok[i] else None,
                   "inplane_deg": inplane[i] if inplane_ok[i] else None,
                   "cali_err_deg": cali[i] if cali_ok[i] else None,
                   "bbox_xyxy": boxes[j] if has_bbox[i] else None}

    def _hot(self) -> Tuple[Any, ...]:
        """What :meth:`samples` reads, in the order it unpacks it (made once: the arrays never
        change, only their contents as records are kept)."""
        hot = self.__dict__.get("_hot_tuple")
        if hot is None:
            v = self._views()
            matrices = (self.matrices["R_sfm"][0], self.matrices["R_cali"][0], self.record_matrices["R_gt"],
                        self.record_matrices["K"])
            hot = self._hot_tuple = (
                matrices, self.bbox, v["R_sfm_valid"], v["R_cali_valid"], v["R_gt_has"], v["K_has"], self.video_ids,
                v["frame_index"], v["split_codes"], self.codes["split"][1], v["category_codes"],
                self.codes["category"][1], *v["azimuth_deg"], *v["elevation_deg"], *v["inplane_deg"],
                *v["cali_err_deg"], v["bbox_xyxy_has"])
        return hot


@dataclass(frozen=True)
class Feature:
    """What one field of a sample holds (``ds.features[name]``).

    ``kind``: ``"value"`` (a scalar), ``"array"`` (a numpy array), ``"list"`` (a list of
    numbers), ``"image"`` (a PIL image) or ``"tensor"`` (a torch tensor). ``dtype``: the
    element type as numpy/torch name it (``"string"`` for text, ``"uint8"`` for image pixels).
    ``shape``: the array shape, ``None`` for a scalar; ``None`` inside it for a size that varies
    (image height and width). ``nullable``: the field may be ``None``. ``unit``: ``"deg"``,
    ``"px"``, ``"rotation"`` or ``"-"``. ``description``: what it means (frames, conventions).
    ``str(feature)`` is a one-line summary, and ``text in feature`` searches it."""

    kind: str
    dtype: str
    shape: Optional[Tuple[Optional[int], ...]]
    nullable: bool
    unit: str
    description: str

    def __str__(self) -> str:
        shape = "" if self.shape is None else " (" + ", ".join("?" if d is None else str(d) for d in self.shape) + ")"
        return f"{self.kind} {self.dtype}{shape}{' or None' if self.nullable else ''}: {self.description}"

    def __contains__(self, text: str) -> bool:
        return text in str(self)


_ROTATION = "camera-from-object, OpenCV axes"
FEATURES: Dict[str, Feature] = {
    "key": Feature("value", "string", None, False, "-", "<video_id>__<frame_index:06d>, unique in the release"),
    "image": Feature("image", "uint8", (None, None, 3), False, "-", "PIL.Image RGB: the object crop"),
    "mask": Feature("image", "uint8", (None, None), True, "-",
                    "PIL.Image L: object mask of the crop (255 = object); None without decode_mask=True or a mask"),
    "video_id": Feature("value", "string", None, False, "-", "the clip"),
    "frame_index": Feature("value", "int64", None, False, "-", "frame number in the source clip"),
    "split": Feature("value", "string", None, False, "-", "train | val | test"),
    "category": Feature("value", "string", None, False, "-", "object category (e.g. car)"),
    "R_sfm": Feature("array", "float64", (3, 3), False, "rotation", f"SfM rotation, {_ROTATION}, in the clip's own SfM frame"),
    "R_cali": Feature("array", "float64", (3, 3), True, "rotation",
                      f"calibrated rotation R_sfm @ delta_R, {_ROTATION} (calibrated releases)"),
    "R_gt": Feature("array", "float64", (3, 3), True, "rotation", f"ground-truth rotation, {_ROTATION} (synthetic clips only)"),
    "K": Feature("array", "float64", (3, 3), True, "px", "intrinsics of the crop, pixels"),
    "azimuth_deg": Feature("value", "float64", None, True, "deg", "azimuth of R_cali, degrees"),
    "elevation_deg": Feature("value", "float64", None, True, "deg", "elevation of R_cali, degrees"),
    "inplane_deg": Feature("value", "float64", None, True, "deg", "in-plane rotation of R_cali, degrees"),
    "cali_err_deg": Feature("value", "float64", None, True, "deg",
                            "the clip's calibration error, degrees (NaN: not calibrated)"),
    "bbox_xyxy": Feature("list", "float64", (4,), True, "px", "the crop's box in the source frame, pixels (x0, y0, x1, y1)"),
}


def sample_features(format: Optional[str] = None, image_size: int = 224) -> Dict[str, Feature]:
    """The :class:`Feature` of every field of a sample in ``format`` (None: PIL images and numpy
    arrays; ``"torch"``: what :func:`acciturn_data.torch.to_torch` gives, the image letterboxed
    to ``image_size``), in the sample dict's order. A fresh dict: callers may modify it."""
    if format != "torch":
        return dict(FEATURES)
    s = int(image_size)
    out = dict(FEATURES)
    out["image"] = Feature("tensor", "float32", (3, s, s), False, "-",
                           f"the crop letterboxed (longer side to {s}, zero-padded), values in [0, 1]")
    out["mask"] = Feature("tensor", "bool", (s, s), False, "-",
                          "object mask letterboxed like the image; the key is absent without decode_mask=True or a mask")
    for name in ("R_sfm", "R_cali", "R_gt", "K"):
        note = "" if name == "R_sfm" else "; NaN when absent"
        note += " (not adjusted to the letterbox)" if name == "K" else ""
        out[name] = replace(FEATURES[name], kind="tensor", nullable=False, description=FEATURES[name].description + note)
    for name in ("azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg"):
        out[name] = replace(FEATURES[name], nullable=False, description=FEATURES[name].description + "; NaN when absent")
    out["bbox_xyxy"] = replace(FEATURES["bbox_xyxy"], kind="tensor", nullable=False,
                               description=FEATURES["bbox_xyxy"].description + "; NaN when absent")
    return out
