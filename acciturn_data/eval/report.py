"""Writing an evaluation report: ``report.json``, ``report.md``, ``per_image.csv`` and PNG
plots: ``error_cdf.png`` always, ``error_vs_azimuth.png`` when the scored items have
ground-truth azimuths (not for relative-pair benchmarks such as ``turntable-heldout``).
``per_image.csv`` has one row per scored item (``id``, ``error_deg``, ``gt_azimuth_deg``) or,
for relative pairs, one per pair (``id_i``, ``id_j``, ``error_deg``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..atomic import write_atomic
from .metrics import ACC_THRESHOLD_DEG


def _plots(out: Path, errors: np.ndarray, azimuth: Optional[np.ndarray], title: str) -> List[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    fig, ax = plt.subplots(figsize=(5, 3.5))
    e = np.sort(errors)
    ax.plot(e, np.arange(1, len(e) + 1) / max(len(e), 1))
    ax.axvline(ACC_THRESHOLD_DEG, color="grey", ls="--", lw=1, label="30°")
    ax.set_xlabel("geodesic error (deg)")
    ax.set_ylabel("fraction ≤ error")
    ax.set_xlim(0, 180)
    ax.set_title(title, fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "error_cdf.png", dpi=120)
    plt.close(fig)
    files.append("error_cdf.png")
    if azimuth is not None and np.isfinite(azimuth).any():
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.scatter(azimuth, errors, s=4, alpha=0.5)
        ax.axhline(ACC_THRESHOLD_DEG, color="grey", ls="--", lw=1)
        ax.set_xlabel("ground-truth azimuth (deg)")
        ax.set_ylabel("geodesic error (deg)")
        ax.set_xlim(-180, 180)
        ax.set_title(title, fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "error_vs_azimuth.png", dpi=120)
        plt.close(fig)
        files.append("error_vs_azimuth.png")
    return files


def write_report(out_dir: "str | Path", report: Dict[str, Any], ids: Sequence[Union[str, Tuple[str, str]]],
                 errors: np.ndarray, azimuth: Optional[np.ndarray]) -> Path:
    """Write the report files into ``out_dir`` and return it; ``ids`` are item ids, or
    ``(id_i, id_j)`` per scored pair."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "per_image.csv", "w", newline="") as f:
        w = csv.writer(f)
        if report["scored_on"] == "relative_pairs":
            w.writerow(["id_i", "id_j", "error_deg"])
            for (a, b), e in zip(ids, errors):
                w.writerow([a, b, f"{e:.6f}"])
        else:
            w.writerow(["id", "error_deg", "gt_azimuth_deg"])
            for k, e, a in zip(ids, errors, azimuth if azimuth is not None else [None] * len(ids)):
                w.writerow([k, f"{e:.6f}", "" if a is None or not np.isfinite(a) else f"{a:.3f}"])
    bench = report["benchmark"]
    report["files"] = ["report.json", "report.md", "per_image.csv"] + _plots(
        out, errors, azimuth, f"{bench['name']} v{bench['version']}")
    write_atomic(out / "report.json", json.dumps(report, indent=2) + "\n")
    m = report["metrics"]
    ci = m.get("ci95", {})
    lines = [
        f"# {bench['name']} (v{bench['version']})",
        "",
        f"- scored: {m['n']} {'pairs' if report['scored_on'] == 'relative_pairs' else 'items'} "
        f"({bench['n_items']} items, ids sha256 `{bench['ids_sha256'][:16]}…`)"
        + (f"; {report['calibration']['n']} other items used only for calibration" if report.get("calibration") else ""),
        f"- predictions: `{report['predictions']['path']}` (sha256 `{report['predictions']['sha256'][:16]}…`)",
        f"- acciturn-data {report['library_version']}",
        "",
        "| metric | value | 95% CI |",
        "|---|---|---|",
        f"| Acc@30° | {100 * m['acc_at_30']:.1f}% | "
        + (f"{100 * ci['acc_at_30'][0]:.1f}-{100 * ci['acc_at_30'][1]:.1f}% |" if ci else "- |"),
        f"| median error | {m['median_deg']:.2f}° | "
        + (f"{ci['median_deg'][0]:.2f}-{ci['median_deg'][1]:.2f}° |" if ci else "- |"),
        f"| mean error | {m['mean_deg']:.2f}° | - |",
    ]
    cal = report.get("calibration")
    if cal:
        lines += ["", f"Global calibration on {cal['n']} items ({cal['split']}, seed {cal['seed']}): "
                      f"R_gt ≈ R_pred @ ΔR, fit error {cal['fit_error_deg']:.2f}°, ΔR = {np.round(cal['delta_R'], 4).tolist()}"]
    if report.get("by_azimuth"):
        lines += ["", "| GT azimuth (deg) | n | Acc@30° | median (deg) |", "|---|---|---|---|"]
        for row in report["by_azimuth"]:
            if row["n"]:
                lines.append(f"| [{row['azimuth_deg'][0]:.0f}, {row['azimuth_deg'][1]:.0f}) | {row['n']} | "
                             f"{100 * row['acc_at_30']:.1f}% | {row['median_deg']:.2f} |")
    write_atomic(out / "report.md", "\n".join(lines) + "\n")
    return out
