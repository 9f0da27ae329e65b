"""Build report: ``build_report.json`` and ``.md`` (per-clip statistics, failures with their
reasons, accuracy against ground truth where the clip has it) and plots: camera trajectories
(viewing directions in each clip's frame) and pose coverage (azimuth histogram of the
calibrated rotations, or of the SfM rotations relative to each clip's first frame)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

from acciturn_data import so3
from acciturn_data.atomic import write_atomic
from acciturn_data.partition import group_positions

from .qa import sign_aligned


def turntable_angles(R: np.ndarray) -> tuple:
    """Camera azimuth (unwrapped) and elevation, degrees, about a clip's turn axis.

    ``R`` are one clip's cam_from_world rotations ``(K, 3, 3)``. The axis is the sign-aligned mean
    of the world-frame axes of consecutive camera motions; viewing directions ``R_kᵀ ẑ`` are
    expressed in a basis around it.
    """
    from scipy.spatial.transform import Rotation

    d = np.swapaxes(R, 1, 2)[:, :, 2]  # viewing directions in the world frame
    if len(R) < 2:
        return np.zeros(len(R)), np.zeros(len(R))
    v = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).as_rotvec()
    axis = sign_aligned(v).sum(0)
    axis = axis / (np.linalg.norm(axis) or 1.0)
    e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    az = np.degrees(np.unwrap(np.arctan2(d @ e2, d @ e1)))
    return az - az[0], np.degrees(np.arcsin(np.clip(d @ axis, -1, 1)))


def _rows(clips, work: Path) -> List[Dict[str, Any]]:
    rows = []
    for c in clips:
        r = json.loads((work / c.clip_id / "result.json").read_text())
        sfm = r.get("sfm", {})
        rows.append({
            "clip_id": c.clip_id, "split": c.split, "status": r["status"], "reason": r.get("reason"),
            "source_frames": r.get("num_source_frames"), "dropped": r.get("dropped", {}),
            "registered": sfm.get("registered"), "sfm_images": sfm.get("num_images"), "matching": sfm.get("matching"),
            "frames_unregistered": r.get("frames_unregistered"), "frames_inconsistent": r.get("frames_inconsistent"),
            "mean_reproj_error_px": sfm.get("mean_reproj_error_px"), "qa": r.get("qa"), "gt_error_deg": r.get("gt_error_deg"),
            "camera": {k: (r.get("camera") or {}).get(k) for k in ("given", "focal_source", "focal_prior_px", "focal_refined_px")},
            "timings_s": dict(r.get("timings_s", {}), **{f"sfm_{k}": v for k, v in sfm.get("timings_s", {}).items()}),
        })
    return rows


def _fmt(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def _stages(timings: Dict[str, float]) -> str:
    """The SfM stage timings of one clip, e.g. ``features 4.1, matching 2.0, mapping 9.3, checks 0.4``."""
    stages = {"features": 0.0, "matching": 0.0, "mapping": 0.0, "checks": 0.0}
    for k, v in timings.items():
        for stage in stages:
            if k.startswith("sfm_") and stage in k:
                stages[stage] += v
    return ", ".join(f"{k} {v:.1f}" for k, v in stages.items() if v)


def write_report(folder: Path, clips, work: Path, release: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import acciturn_data

    folder.mkdir(parents=True, exist_ok=True)
    rows = _rows(clips, work)
    manifest = json.loads((Path(release) / "manifest.json").read_text())
    summary = {"release": str(release), "name": manifest["name"], "version": manifest["version"],
               "calibrated": manifest["calibrated"], "clips": rows,
               "counts": {s: sum(r["status"] == s for r in rows) for s in ("ok", "rejected", "failed")}}
    summary["partial"] = {
        "clips_ok": sum(r["status"] == "ok" and bool(r["frames_unregistered"] or r["frames_inconsistent"]) for r in rows),
        "frames_unregistered": sum(r["frames_unregistered"] or 0 for r in rows if r["status"] == "ok"),
        "frames_inconsistent": sum(r["frames_inconsistent"] or 0 for r in rows if r["status"] == "ok")}
    summary["gave_up_budget"] = sum((r["reason"] or "").startswith("gave up: budget") for r in rows)
    write_atomic(folder / "build_report.json", json.dumps(summary, indent=1))
    lines = [f"# Build report: {manifest['name']} {manifest['version']}", "",
             f"clips ok {summary['counts']['ok']}, rejected {summary['counts']['rejected']}, failed {summary['counts']['failed']}; "
             f"calibrated: {manifest['calibrated']}; partial clips shipped {summary['partial']['clips_ok']} "
             f"({summary['partial']['frames_unregistered']} unregistered frames and "
             f"{summary['partial']['frames_inconsistent']} frames cut off at a rotation break dropped); gave up on the time budget "
             f"{summary['gave_up_budget']}", "",
             "| clip | split | status | frames | registered | reproj px | focal px (prior → refined) | FOV ° | "
             "GT median ° | GT p90 ° | SfM s | SfM stages s | reason |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        gt = r["gt_error_deg"] or {}
        sfm_s = sum(v for k, v in r["timings_s"].items() if k.startswith("sfm_"))
        cam, qa = r["camera"], r["qa"] or {}
        focal = ("-" if cam["focal_prior_px"] is None else
                 f"{cam['focal_prior_px']:.0f} (given)" if cam["given"] else
                 f"{cam['focal_prior_px']:.0f} ({cam['focal_source']}) → {_fmt(cam['focal_refined_px'], '.0f')}")
        lines.append(f"| {r['clip_id']} | {r['split']} | {r['status']} | {r['source_frames']} | "
                     f"{r['registered'] if r['registered'] is not None else '-'}/{r['sfm_images'] or '-'} | "
                     f"{_fmt(r['mean_reproj_error_px'])} | {focal} | {_fmt(qa.get('fov_deg'), '.1f')} | "
                     f"{_fmt(gt.get('median'))} | {_fmt(gt.get('p90'))} | "
                     f"{sfm_s:.1f} | {_stages(r['timings_s'])} | {r['reason'] or ''} |")
    ds = acciturn_data.load(split=None, source=release)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    clip_positions = group_positions(ds.video_ids)
    R_sfm = ds.R_sfm()
    for vid, pos in clip_positions.items():
        az, el = turntable_angles(R_sfm[pos])
        frames = np.asarray(ds.frame_indices)[pos]
        axes[0].plot(frames, az, ".-", ms=2, label=f"{vid} (elev. {np.median(el):.0f}°)")
    axes[0].set_xlabel("frame index")
    axes[0].set_ylabel("camera azimuth about the clip's turn axis (deg)")
    axes[0].set_title("camera trajectories")
    if axes[0].lines:
        axes[0].legend(fontsize=6)
    if manifest["calibrated"]:
        az = ds.rows.column("azimuth_deg").to_numpy()
        axes[1].hist(az, bins=24, range=(-180, 180))
        axes[1].set_xlabel("calibrated azimuth (deg)")
    else:
        ang = np.concatenate([np.zeros(0)] + [so3.angle_of(so3.relative(R_sfm[pos], R_sfm[pos[0]]))
                                              for pos in clip_positions.values()])
        axes[1].hist(ang, bins=18, range=(0, 180))
        axes[1].set_xlabel("rotation from the clip's first frame (deg)")
    axes[1].set_title("pose coverage")
    fig.tight_layout()
    fig.savefig(folder / "poses.png", dpi=110)
    plt.close(fig)
    lines += ["", "![camera trajectories and pose coverage](poses.png)", ""]
    write_atomic(folder / "build_report.md", "\n".join(lines) + "\n")
    return folder
