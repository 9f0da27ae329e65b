"""Benchmark evaluator for third-party pose models (no torch, no baseline import).

``evaluate(predictions, benchmark=..., data=...)`` scores a prediction file on a named
benchmark (PASCAL3D+ cars, or a release's held-out clips); ``evaluate(predictions,
ground_truth=...)`` scores it against any ground-truth file; ``evaluate_model(fn, ...)`` runs
a Python callable (list of PIL crops → ``(B, 3, 3)`` rotations, acciturn convention) over a
benchmark and scores it. See docs/benchmark.md.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from .. import __version__, so3
from ..errors import EvalError
from .benchmarks import BENCHMARKS, Benchmark, Item, get_benchmark, ids_sha256
from .formats import PredictionFormatError, RotationTable, read_rotations, write_rotations
from .metrics import by_azimuth, global_alignment, relative_pair_errors_deg, relative_pairs, rotation_errors_deg, summarize
from ..outputs import check_output
from .report import write_report

__all__ = ["evaluate", "evaluate_model", "parse_calibrate_on", "BENCHMARKS", "get_benchmark",
           "PredictionFormatError", "read_rotations", "write_rotations"]


def parse_calibrate_on(spec: Optional[str]) -> Optional[tuple]:
    """``"train:100"`` → ``("train", 100)``; ``None``/``""``/``"none"`` → None."""
    if not spec or spec == "none":
        return None
    split, _, n = spec.partition(":")
    if split not in ("train", "gt") or not n.isdigit() or int(n) < 1:
        raise EvalError(f"--calibrate-on {spec!r}: expected train:N (benchmarks) or gt:N (custom ground truth)")
    return split, int(n)


class _KnownIds:
    """Ids a prediction file may hold: the scored and calibration items, and (looked up only
    when an id is not among those) any item of the benchmark's train split."""

    def __init__(self, ids: Sequence[str], more: Optional[Callable[[], Sequence[str]]]) -> None:
        self.ids, self.more = set(ids), more

    def __contains__(self, key: object) -> bool:
        if key in self.ids:
            return True
        if self.more is not None:
            self.ids |= set(self.more())
            self.more = None
        return key in self.ids


def _custom_items(gt: RotationTable) -> List[Item]:
    az = so3.matrix_to_euler(gt.R, degrees=True)[0]
    return [Item(k, R, float(a), None, lambda: None) for k, R, a in zip(gt.ids, gt.R, az)]


def evaluate(
    predictions: "str | Path",
    *,
    benchmark: Optional[str] = None,
    data: Optional[str] = None,
    ground_truth: Optional["str | Path"] = None,
    calibrate_on: Optional[str] = None,
    unit: str = "deg",
    convention: str = "acciturn",
    seed: int = 0,
    bootstrap: int = 1000,
    out: Optional["str | Path"] = None,
    overwrite: bool = False,
) -> Dict[str, Any]:
    """Score a prediction file and return the report dict (written to ``out`` if given).

    Give ``benchmark`` (+ ``data``: the PASCAL3D+ root, or a release for turntable-heldout) or
    ``ground_truth`` (a file in the prediction format). ``calibrate_on="train:100"`` estimates the
    global ``ΔR`` (``R_gt ≈ R_pred @ ΔR``) on 100 seeded train items, whose predictions must
    be in the file too; ``"gt:N"`` uses N seeded ground-truth rows of a custom set, which are
    then left out of the scored items (the report's ``benchmark.n_items`` and ``metrics.n``
    count what was scored; ``calibration.n`` what was used to calibrate).
    ``turntable-heldout`` scores relative rotations against the release's ``R_sfm`` (exact for
    relative rotations, whatever each clip's SfM frame).
    ``unit``/``convention`` are the file-level defaults for rows that do not say.
    ``out`` must be new, empty, or (with ``overwrite``) a report folder of ours, and not inside
    or above an input (:func:`acciturn_data.outputs.check_output`).
    """
    if out is not None:  # predictions.jsonl in the report folder is never rewritten by the report
        own = (Path(out) / "predictions.jsonl").resolve()
        check_output(out, "report", overwrite=overwrite,
                     inputs=[p for p in (predictions, ground_truth, data)
                             if p is not None and Path(str(p)).exists() and Path(str(p)).resolve() != own])
    cal_spec = parse_calibrate_on(calibrate_on)
    cal_items: List[Item] = []
    if ground_truth is not None:
        gt = read_rotations(ground_truth, default_unit=unit, default_convention=convention)
        items = _custom_items(gt)
        bench_info = {"name": f"custom:{Path(ground_truth).name}", "version": 1, "ground_truth_sha256": gt.sha256}
        relative = False
        if cal_spec:
            if cal_spec[0] != "gt":
                raise EvalError("with --ground-truth, calibrate with gt:N")
            if cal_spec[1] >= len(items):
                raise EvalError(f"{ground_truth}: gt:{cal_spec[1]} would calibrate on all {len(items)} ground-truth "
                                "rows and leave none to score; use fewer")
            pick = set(np.random.default_rng(seed).choice(len(items), size=cal_spec[1], replace=False).tolist())
            cal_items = [it for i, it in enumerate(items) if i in pick]
            items = [it for i, it in enumerate(items) if i not in pick]  # calibration rows are not scored
    else:
        if benchmark is None or data is None:
            raise EvalError("give a benchmark and its data, or a ground-truth file")
        bench: Benchmark = get_benchmark(benchmark)
        items = bench.items(data)
        bench_info = {"name": bench.name, "version": bench.version, "description": bench.description}
        relative = bench.relative
        if cal_spec:
            if relative:
                raise EvalError(f"{bench.name} is scored on relative rotations and needs no calibration")
            if cal_spec[0] != "train":
                raise EvalError("with --benchmark, calibrate with train:N")
            cal_items = bench.calibration_items(data, cal_spec[1], seed)
    ids = [it.image_id for it in items]
    all_ids = list(dict.fromkeys(ids + [it.image_id for it in cal_items]))
    known = _KnownIds(all_ids, (lambda: bench.train_ids(data)) if ground_truth is None else None)
    preds = read_rotations(predictions, default_unit=unit, default_convention=convention,
                           expected_ids=known, required_ids=all_ids)
    R_pred = preds.lookup(ids)
    R_gt = np.stack([it.R_gt for it in items])
    calibration = None
    if cal_items:
        cal_ids = [it.image_id for it in cal_items]
        delta, fit = global_alignment(preds.lookup(cal_ids), np.stack([it.R_gt for it in cal_items]))
        R_pred = R_pred @ delta
        calibration = {"split": cal_spec[0], "n": len(cal_items), "seed": seed, "ids_sha256": ids_sha256(cal_ids),
                       "delta_R": delta.tolist(), "fit_error_deg": fit}
    azimuth = np.array([np.nan if it.azimuth_deg is None else it.azimuth_deg for it in items], dtype=np.float64)
    if relative:
        groups = np.array([it.group for it in items])
        errors = relative_pair_errors_deg(R_pred, R_gt, groups)
        pairs = relative_pairs(groups)
        scored_ids, scored_az, breakdown = [(ids[i], ids[j]) for i, j in pairs], None, None
    else:
        errors = rotation_errors_deg(R_pred, R_gt)
        scored_ids, scored_az = ids, azimuth
        breakdown = by_azimuth(errors, azimuth) if np.isfinite(azimuth).all() else None
    report: Dict[str, Any] = {
        "benchmark": dict(bench_info, ids_sha256=ids_sha256(ids), n_items=len(ids)),
        "scored_on": "relative_pairs" if relative else "items",
        "library_version": __version__,
        "predictions": {"path": str(predictions), "sha256": preds.sha256},
        "settings": {"unit": unit, "convention": convention, "calibrate_on": calibrate_on, "seed": seed},
        "calibration": calibration,
        "metrics": summarize(errors, bootstrap=bootstrap, seed=seed),
        "by_azimuth": breakdown,
    }
    if out is not None:
        write_report(out, report, scored_ids, errors, scored_az)
    return report


def evaluate_model(
    model: Callable[[List[Any]], Any],
    benchmark: str,
    data: str,
    *,
    batch_size: int = 32,
    calibrate_on: Optional[str] = None,
    seed: int = 0,
    bootstrap: int = 1000,
    out: Optional["str | Path"] = None,
    overwrite: bool = False,
) -> Dict[str, Any]:
    """Run ``model`` (list of PIL RGB crops → array ``(B, 3, 3)``, camera-from-object, OpenCV
    axes) over the benchmark's items (and calibration items), write its predictions to
    ``out/predictions.jsonl`` and score them like :func:`evaluate`."""
    from tqdm import tqdm

    if out is not None:
        check_output(out, "report", overwrite=overwrite, inputs=[data] if Path(str(data)).exists() else [])
    bench = get_benchmark(benchmark)
    items = bench.items(data)
    cal = parse_calibrate_on(calibrate_on)
    if cal:
        test_ids = {it.image_id for it in items}
        items = items + [it for it in bench.calibration_items(data, cal[1], seed) if it.image_id not in test_ids]
    ids: List[str] = []
    mats: List[np.ndarray] = []
    for start in tqdm(range(0, len(items), batch_size), desc=f"predicting {benchmark}", unit="batch"):
        batch = items[start : start + batch_size]
        R = np.asarray(model([it.load_crop() for it in batch]), dtype=np.float64).reshape(-1, 3, 3)
        if len(R) != len(batch):
            raise EvalError(f"model returned {len(R)} rotations for {len(batch)} images")
        ids += [it.image_id for it in batch]
        mats.append(R)
    out_dir = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="acciturn-eval-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    pred_path = write_rotations(out_dir / "predictions.jsonl", ids, np.concatenate(mats))
    return evaluate(pred_path, benchmark=benchmark, data=data, calibrate_on=calibrate_on, seed=seed,
                    bootstrap=bootstrap, out=out, overwrite=True)
