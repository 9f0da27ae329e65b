"""Score a build of rendered clips against its ground truth: what QA shipped, and how right it is.

For each build work folder (``OUT.work`` of ``acciturn build RECIPE --out OUT``, rendered clips,
whose ``sources/<clip>/meta.json`` holds the true K) prints the clips shipped, the shipped
frames that are *right* (within 5° of the truth after the clip's one best alignment
``R_sfm ≈ R_gt S``, ``S`` refitted five times on the frames within max(3× the median error, 2°))
and those further off, the median and worst shipped clip error (median pairwise relative-rotation
error, from each clip's ``result.json``), the clips shipped above 5°, the rejected clips with
their errors, the self-calibrated field of view against the truth, and the SfM seconds per 100
frames (median, worst; wall-clock, so only comparable between runs on the same idle machine).

    python benchmarks/score_build.py OUT.work [OUT2.work ...] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from acciturn_data import so3  # noqa: E402
from builders.intrinsics import fov_from_focal  # noqa: E402

RIGHT_DEG = 5.0


def right_frames(R_sfm: np.ndarray, R_gt: np.ndarray, bound_deg: float = RIGHT_DEG) -> np.ndarray:
    """Per frame: within ``bound_deg`` of the truth after the clip's best alignment ``R_sfm ≈ R_gt S``
    (cam_from_object rotations ``(N, 3, 3)``; ``S`` acts on the object side)."""
    def fit(keep):
        return so3.project_to_so3((np.swapaxes(R_gt[keep], -1, -2) @ R_sfm[keep]).sum(0))

    S = fit(np.ones(len(R_sfm), bool))
    for _ in range(5):
        err = so3.geodesic_deg(R_sfm, R_gt @ S)
        S = fit(err <= max(3 * np.median(err), 2.0))
    return so3.geodesic_deg(R_sfm, R_gt @ S) <= bound_deg


def score(work: Path) -> Dict[str, Any]:
    shipped: List[Dict[str, Any]] = []
    rejected: List[Dict[str, Any]] = []
    fov_bias, sfm_per_100 = [], []
    for path in sorted(work.glob("*/result.json")):
        r = json.loads(path.read_text())
        clip, err = r["clip_id"], (r.get("gt_error_deg") or {}).get("median")
        meta = work / "sources" / clip / "meta.json"
        cam = r.get("camera") or {}
        if meta.is_file() and cam.get("focal_refined_px"):
            true_focal = json.loads(meta.read_text())["K"][0][0]
            fov_bias.append(fov_from_focal(cam["width"], cam["focal_refined_px"]) - fov_from_focal(cam["width"], true_focal))
        timings = (r.get("sfm") or {}).get("timings_s") or {}
        if timings and r.get("num_source_frames"):
            sfm_per_100.append(sum(timings.values()) * 100 / r["num_source_frames"])
        if r["status"] != "ok":
            rejected.append({"clip": clip, "status": r["status"], "error_deg": err, "reason": r.get("reason")})
            continue
        frames = [f for f in r["frames"] if f.get("R_sfm") is not None and f.get("R_gt") is not None]
        ok = right_frames(np.asarray([f["R_sfm"] for f in frames]), np.asarray([f["R_gt"] for f in frames]))
        shipped.append({"clip": clip, "error_deg": err, "right": int(ok.sum()), "off": int((~ok).sum())})
    errs = [c["error_deg"] for c in shipped if c["error_deg"] is not None]
    return {"work": str(work), "clips": len(shipped) + len(rejected), "shipped": len(shipped),
            "frames_right": sum(c["right"] for c in shipped), "frames_off": sum(c["off"] for c in shipped),
            "median_clip_error_deg": float(np.median(errs)) if errs else None,
            "worst_clip_error_deg": float(max(errs)) if errs else None,
            "shipped_above_5deg": [(c["clip"], round(c["error_deg"], 2)) for c in shipped if (c["error_deg"] or 0) > RIGHT_DEG],
            "rejected": rejected,
            "fov_bias_deg": {"mean": float(np.mean(fov_bias)), "mean_abs": float(np.mean(np.abs(fov_bias)))} if fov_bias else None,
            "sfm_s_per_100_frames": {"median": float(np.median(sfm_per_100)), "worst": float(max(sfm_per_100))} if sfm_per_100 else None}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("work", nargs="+", type=Path, help="build work folders (OUT.work)")
    parser.add_argument("--json", type=Path, default=None, help="also write the scores here")
    args = parser.parse_args()
    scores = []
    for work in args.work:
        if not work.is_dir():
            print(f"score_build: {work}: not a folder", file=sys.stderr)
            return 2
        s = score(work)
        scores.append(s)
        fov = s["fov_bias_deg"] or {}
        cost = s["sfm_s_per_100_frames"] or {}
        print(f"{work}: shipped {s['shipped']} of {s['clips']} clips; frames right {s['frames_right']}, "
              f"off {s['frames_off']}; clip error median {s['median_clip_error_deg']:.2f}°, worst "
              f"{s['worst_clip_error_deg']:.2f}°; above 5°: {s['shipped_above_5deg'] or 'none'}; field-of-view "
              f"bias {fov.get('mean', float('nan')):+.2f}° (mean abs {fov.get('mean_abs', float('nan')):.2f}°); "
              f"SfM s/100 frames median {cost.get('median', float('nan')):.1f}, worst {cost.get('worst', float('nan')):.1f}")
        for r in s["rejected"]:
            e = "-" if r["error_deg"] is None else f"{r['error_deg']:.2f}°"
            print(f"    {r['status']}: {r['clip']} ({e}) {r['reason']}")
    if args.json:
        args.json.write_text(json.dumps(scores, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
