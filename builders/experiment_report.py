"""The report of ``acciturn experiment method``: ``report.json``, ``report.md`` and four plots.
Imports nothing of :mod:`builders.experiment` (which imports this module).

Numbers: Acc@30° is the share of images with a geodesic error ≤ 30° (π/6), the median error in
degrees, both after the benchmark's one global rotation; AUROC is how well a clip's calibration
error ranks the corrupted training clips above the clean ones (1.0: perfectly, 0.5: chance).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from acciturn_data.atomic import write_atomic

REPORT_FILES = ("report.json", "report.md", "error_cdf.png", "acc_vs_max_cali_err.png", "cali_err_hist.png",
                "azimuth.png")
TARGETS = {"stage2_acc_at_30": 0.85, "stage2_median_deg": 12.0, "stage2_minus_stage1_acc_points": 10.0,
           "cali_err_auroc": 0.95, "filter_gain_acc_points": 5.0}


def threshold_tag(t: Optional[float]) -> str:
    """The name part of a stage-2 run trained with ``max_cali_err = t`` (degrees): ``"none"``
    for no filter, else the whole degrees (``stage2-7``)."""
    return "none" if t is None else f"{int(t)}"


def auroc(scores: Sequence[float], positive: Sequence[bool]) -> Optional[float]:
    """Area under the ROC curve of ``scores`` for the ``positive`` class (ties count half);
    None when either class is empty."""
    s, y = np.asarray(scores, dtype=np.float64), np.asarray(positive, dtype=bool)
    pos, neg = s[y], s[~y]
    if not len(pos) or not len(neg):
        return None
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def _pct(x: Optional[float]) -> str:
    return "–" if x is None else f"{100 * x:.1f}%"


def _deg(x: Optional[float]) -> str:
    return "–" if x is None else f"{x:.1f}°"


def write_report(out: Path, settings: Dict[str, Any], done: Dict[str, Any], results: Dict[str, Any],
                 clips: List[Dict[str, Any]], corruption: Optional[Dict[str, Any]], videos: List[Dict[str, Any]]) -> Dict[str, Any]:
    """Write the report files into ``out`` and return the report dict; the stage-2 runs are
    those of ``settings["thresholds"]`` (``max_cali_err`` in degrees, None: no filter)."""
    thresholds = [None if t is None else float(t) for t in settings["thresholds"]]
    train = [c for c in clips if c["split"] == "train"]
    corrupt = [c["corruption"] is not None for c in train]
    scores = [c["cali_err_deg"] for c in train]
    # the injected label, and the clips' actual SfM error against ground truth (natural failures count too)
    sfm_bad = [c["sfm_err_vs_gt_deg"] > 10.0 for c in train]
    stage2 = {t: results.get(f"stage2-{threshold_tag(t)}") for t in thresholds}
    val_acc = {t: r["val"]["acc_at_30"] for t, r in stage2.items() if r and r.get("val")}
    chosen = max(val_acc, key=lambda t: (val_acc[t], t is not None and -t)) if val_acc else None
    s1 = results.get("stage1", {}).get("heldout")
    s2c = stage2.get(chosen, {}).get("heldout") if chosen in stage2 and stage2.get(chosen) else None
    s2none = stage2.get(None, {}).get("heldout") if stage2.get(None) else None
    status = {v["status"]: 0 for v in videos}
    for v in videos:
        status[v["status"]] += 1
    measured = {
        "stage1_heldout_acc_at_30": s1 and s1["acc_at_30"], "stage1_heldout_median_deg": s1 and s1["median_deg"],
        "chosen_max_cali_err": chosen,
        "stage2_heldout_acc_at_30": s2c and s2c["acc_at_30"], "stage2_heldout_median_deg": s2c and s2c["median_deg"],
        "stage2_minus_stage1_acc_points": (s2c and s1) and 100 * (s2c["acc_at_30"] - s1["acc_at_30"]),
        "cali_err_auroc_injected": auroc(scores, corrupt),
        "cali_err_auroc_sfm_err_over_10deg": auroc(scores, sfm_bad),
        "filter_gain_acc_points": (s2c and s2none) and 100 * (s2c["acc_at_30"] - s2none["acc_at_30"]),
    }
    met = {
        "stage2_acc_at_30": measured["stage2_heldout_acc_at_30"] is not None and measured["stage2_heldout_acc_at_30"] >= TARGETS["stage2_acc_at_30"],
        "stage2_median_deg": measured["stage2_heldout_median_deg"] is not None and measured["stage2_heldout_median_deg"] <= TARGETS["stage2_median_deg"],
        "stage2_minus_stage1_acc_points": (measured["stage2_minus_stage1_acc_points"] or -1e9) >= TARGETS["stage2_minus_stage1_acc_points"],
        "cali_err_auroc": (measured["cali_err_auroc_injected"] or 0) >= TARGETS["cali_err_auroc"],
        "filter_gain_acc_points": (measured["filter_gain_acc_points"] or -1e9) >= TARGETS["filter_gain_acc_points"],
    }
    table = []
    for name, r in results.items():
        h, v = r["heldout"], r.get("val") or {}
        thr = None if name == "stage1" else name.split("-", 1)[1]
        info = done.get(name, {})
        table.append({"model": name, "max_cali_err": thr, "train_clips": info.get("train_clips"),
                      "train_s": info.get("s") if name != "stage1" else done["stage1"].get("s"),
                      "val_acc_at_30": v.get("acc_at_30"), "val_median_deg": v.get("median_deg"),
                      "heldout_acc_at_30": h["acc_at_30"], "heldout_median_deg": h["median_deg"], "heldout_n": h["n"],
                      "heldout_ci95_median": h.get("ci95")})
    times = {k: v.get("s") for k, v in done.items() if isinstance(v, dict) and v.get("s") is not None}
    report = {
        "experiment": "method", "size": settings["size"], "settings": settings,
        "clips": {"status": status, "train_ok": len(train), "train_corrupt": int(sum(corrupt)),
                  "val_ok": sum(1 for c in clips if c["split"] == "val"),
                  "corrupt_kinds": {k: sum(1 for c in train if c["corruption"] == k) for k in ("flip", "scale", "noise")}},
        "models": table, "measured": measured, "chosen_on_val": bool(val_acc), "targets": TARGETS, "targets_met": met, "seconds": times,
        "per_clip": clips,
        "paths": {"json": str(out / "report.json"), "markdown": str(out / "report.md")},
    }
    plots = _plots(out, results, clips, chosen, thresholds)
    report["plots"] = plots
    write_atomic(out / "report.json", json.dumps(report, indent=1))
    write_atomic(out / "report.md", _markdown(report))
    return report


def _markdown(r: Dict[str, Any]) -> str:
    m, c = r["measured"], r["clips"]
    lines = [f"# Method experiment ({r['size']})", "",
             f"Clips: {c['status']}; train clips that passed QA: {c['train_ok']} "
             f"({c['train_corrupt']} with corrupted SfM rotations: {c['corrupt_kinds']}); val clips: {c['val_ok']}.", "",
             "Acc@30° = share of held-out images with a rotation error ≤ 30°; median in degrees; both after one global "
             + ("rotation estimated on half of the held-out release's clips (axis drawings of new clips), scored on the "
                "other half. " if r["settings"].get("domain") == "axes" else
                "rotation estimated on the benchmark's calibration images. ")
             + "Val = validation clips of training instances "
             "(used to choose max_cali_err; the held-out numbers choose nothing).", "",
             "| model | max_cali_err | train clips | val Acc@30° | val median | held-out Acc@30° | held-out median | train s |",
             "|---|---|---|---|---|---|---|---|"]
    for t in r["models"]:
        trained = t["train_s"] is not None  # a model trained in this run: its clips and seconds are known
        train_clips = ("all" if t["train_clips"] is None else t["train_clips"]) if trained else None
        cells = [t["model"], t["max_cali_err"] or "–", train_clips, _pct(t["val_acc_at_30"]), _deg(t["val_median_deg"]),
                 _pct(t["heldout_acc_at_30"]), _deg(t["heldout_median_deg"]), f"{t['train_s']:.0f}" if trained else None]
        lines.append("|" + "|".join(" " if c is None else f" {c} " for c in cells) + "|")
    au = m["cali_err_auroc_injected"]
    choice = (f"Chosen on validation: max_cali_err = {m['chosen_max_cali_err']} (None: no filter)." if r["chosen_on_val"]
              else "No validation scores (fewer than 2 val clips passed QA): stage 2 without a filter is shown.")
    lines += ["", choice,
              f"Calibration error vs injected corruption: AUROC {au:.3f}" if au is not None else "AUROC: no corrupt or no clean clip",
              f"(vs the clips' own SfM error > 10° against ground truth: "
              f"{m['cali_err_auroc_sfm_err_over_10deg'] if m['cali_err_auroc_sfm_err_over_10deg'] is None else round(m['cali_err_auroc_sfm_err_over_10deg'], 3)}).",
              "", "| target | wanted | measured | met |", "|---|---|---|---|",
              f"| stage 2 Acc@30° | ≥ 85% | {_pct(m['stage2_heldout_acc_at_30'])} | {r['targets_met']['stage2_acc_at_30']} |",
              f"| stage 2 median | ≤ 12° | {_deg(m['stage2_heldout_median_deg'])} | {r['targets_met']['stage2_median_deg']} |",
              f"| stage 2 − stage 1 Acc@30° | ≥ 10 points | {_num(m['stage2_minus_stage1_acc_points'])} | "
              f"{r['targets_met']['stage2_minus_stage1_acc_points']} |",
              f"| AUROC of cali_err, corrupt vs clean | ≥ 0.95 | {_num(au, 3)} | {r['targets_met']['cali_err_auroc']} |",
              f"| filter gain over no filter | ≥ 5 points | {_num(m['filter_gain_acc_points'])} | "
              f"{r['targets_met']['filter_gain_acc_points']} |",
              "", "Seconds per step: " + ", ".join(f"{k} {v:.0f}" for k, v in r["seconds"].items()), "",
              "Plots: " + ", ".join(r["plots"]), ""]
    return "\n".join(lines)


def _num(x: Optional[float], digits: int = 1) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _save(fig: Any, out: Path, name: str) -> str:
    """Lay ``fig`` out, write it to ``out / name`` (110 dpi) and close it; returns ``name``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def _plots(out: Path, results: Dict[str, Any], clips: List[Dict[str, Any]], chosen: Optional[float],
           thresholds: Sequence[Optional[float]]) -> List[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, r in results.items():
        e = np.sort(np.asarray(r["heldout"]["errors"]))
        ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=name)
    ax.axvline(30, color="grey", ls=":")
    ax.set(xlabel="rotation error on held-out images (°)", ylabel="share of images", xlim=(0, 180), title="error CDF")
    ax.legend()
    files.append(_save(fig, out, "error_cdf.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    labels = [threshold_tag(t) for t in thresholds if f"stage2-{threshold_tag(t)}" in results]
    for split, style in (("heldout", "o-"), ("val", "s--")):
        ys = [(results[f"stage2-{lab}"].get(split) or {}).get("acc_at_30") for lab in labels]
        ax.plot(labels, [np.nan if y is None else 100 * y for y in ys], style, label=f"stage 2, {split}")
    if "stage1" in results:
        ax.axhline(100 * results["stage1"]["heldout"]["acc_at_30"], color="grey", ls=":", label="stage 1, heldout")
    ax.set(xlabel="max_cali_err (°) of the stage-2 training clips", ylabel="Acc@30° (%)", title="accuracy vs filter")
    ax.legend()
    files.append(_save(fig, out, "acc_vs_max_cali_err.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    train = [c for c in clips if c["split"] == "train" and c["cali_err_deg"] is not None]
    bins = np.linspace(0, max([60.0] + [c["cali_err_deg"] for c in train]), 31)
    ax.hist([c["cali_err_deg"] for c in train if c["corruption"] is None], bins=bins, alpha=0.7, label="clean")
    ax.hist([c["cali_err_deg"] for c in train if c["corruption"] is not None], bins=bins, alpha=0.7, label="corrupt")
    for t in thresholds:
        if t is not None:
            ax.axvline(t, color="grey", ls=":")
    ax.set(xlabel="calibration error of a training clip (°)", ylabel="clips", title="calibration error, corrupt vs clean")
    ax.legend()
    files.append(_save(fig, out, "cali_err_hist.png"))

    shown = [n for n in ("stage1", f"stage2-{threshold_tag(chosen)}") if n in results]
    fig, axes = plt.subplots(1, len(shown), figsize=(4.5 * len(shown), 4), squeeze=False)
    for ax, name in zip(axes[0], shown):
        h = results[name]["heldout"]
        ax.scatter(h["azimuth_true"], h["azimuth_pred"], s=6)
        ax.set(xlabel="true azimuth (°)", ylabel="predicted azimuth (°)", title=name, xlim=(-180, 180), ylim=(-180, 180))
    files.append(_save(fig, out, "azimuth.png"))
    return files
