"""SfM accuracy and speed against ground truth:

* SIFT and ALIKED+LightGlue side by side on the same synthetic clips (relative-rotation error
  median / p90 in degrees, registered share, seconds), and on templeRing when
  ../shared/realdata is present;
* stage timings per 100 frames (features, matching, mapping) for SIFT;
* next-10 sequential matching against exhaustive matching on the same clip.

    python benchmarks/bench_sfm.py --out benchmarks/results [--frames 40]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from acciturn_data import so3
from builders.clips import Clip
from builders.pipeline import BuildConfig, process_clip
from builders.sfm import SfmOptions, run_sfm_isolated
from builders.synthetic import SyntheticClipSpec, render_clip

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


def _score(res, names, R_gt):
    reg = [n for n in names if n in res.R]
    if len(reg) < 2:
        return {"registered_share": len(reg) / len(names), "median_deg": None, "p90_deg": None}
    err = so3.pairwise_relative_errors_deg(res.rotations(reg), np.stack([R_gt[n] for n in reg]))
    return {"registered_share": len(reg) / len(names), "median_deg": float(np.median(err)), "p90_deg": float(np.percentile(err, 90))}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, timing = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for mesh, tex in (("box", "photo:chelsea"), ("duck", "photo:astronaut"), ("globe", "photo:astronaut")):
            spec = SyntheticClipSpec(mesh, mesh=mesh, texture=tex, frames=args.frames, image_size=256, deg_per_frame=3.0)
            src = render_clip(spec, tmp / "src" / mesh)
            K = json.loads((src / "meta.json").read_text())["K"]
            clip = Clip(mesh, str(src / "frames"), fx=K[0][0], fy=K[1][1], cx=K[0][2], cy=K[1][2])
            r = process_clip(clip, tmp / "work", BuildConfig(sfm=SfmOptions(num_threads=args.threads)))
            if r["status"] != "ok":  # the crops and intrinsics below come from a successful pass
                print(json.dumps({"clip": mesh, "skipped": r["reason"]}))
                continue
            work = tmp / "work" / mesh
            names = [f["name"] for f in r["frames"]]
            Ks = {f["name"]: np.asarray(f["K"]) for f in r["frames"]}
            R_gt = {f["name"]: np.asarray(f["R_gt"]) for f in r["frames"]}
            for features, matching in (("sift", "sequential"), ("sift", "exhaustive"), ("aliked+lightglue", "sequential")):
                # one pass, no fallback; "exhaustive" = every frame with every later frame
                opts = SfmOptions(features=features, num_threads=args.threads, exhaustive_max_frames=0,
                                  overlap=len(names) if matching == "exhaustive" else 10)
                t = time.perf_counter()
                res = run_sfm_isolated(work / "sfm_images", names, Ks, tmp / f"sfm-{mesh}-{features}-{matching}", opts, work / "sfm_masks")
                wall = time.perf_counter() - t
                row = {"clip": mesh, "frames": len(names), "features": features, "matching": matching, "seconds": wall,
                       **_score(res, names, R_gt), "timings_s": res.timings_s}
                rows.append(row)
                print(json.dumps(row))
                if features == "sift" and matching == "sequential":
                    per100 = {k: v * 100 / len(names) for k, v in res.timings_s.items()}
                    timing.append({"clip": mesh, **per100})
        temple = REALDATA / "middlebury" / "templeRing"
        if temple.is_dir():
            names, Ks, Rs = [], {}, {}
            for line in (temple / "templeR_par.txt").read_text().splitlines()[1:]:
                v = line.split()
                if v:
                    nums = np.array(v[1:], dtype=float)
                    names.append(v[0])
                    Ks[v[0]], Rs[v[0]] = nums[:9].reshape(3, 3), nums[9:18].reshape(3, 3)
            names.sort()
            for features, fallback in (("sift", 0.0), ("sift", 0.9), ("aliked+lightglue", 0.9)):
                opts = SfmOptions(features=features, num_threads=args.threads, fallback_share=fallback)
                t = time.perf_counter()
                res = run_sfm_isolated(temple, names, Ks, tmp / f"temple-{features}-{fallback}", opts)
                row = {"clip": "templeRing", "frames": len(names), "features": features,
                       "matching": res.matching if res.ok else ("sequential" if fallback == 0 else "auto"),
                       "seconds": time.perf_counter() - t, **_score(res, names, Rs), "timings_s": res.timings_s}
                rows.append(row)
                print(json.dumps(row))
    (out / "sfm.json").write_text(json.dumps({"rows": rows, "sift_seconds_per_100_frames": timing}, indent=2))
    lines = ["| clip | frames | features | matching | registered | median ° | p90 ° | seconds |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        lines.append(f"| {r['clip']} | {r['frames']} | {r['features']} | {r['matching']} | {r['registered_share']:.0%} | "
                     f"{f(r['median_deg'])} | {f(r['p90_deg'])} | {r['seconds']:.0f} |")
    lines += ["", "SIFT seconds per 100 frames: " + "; ".join(
        f"{t['clip']}: " + ", ".join(f"{k.replace('_s', '')} {v:.1f}" for k, v in t.items() if k != "clip") for t in timing)]
    (out / "sfm.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
