"""SfM accuracy and speed against ground truth:

* intrinsics given vs withheld (one self-calibrated camera per clip) on the renders of the
  accuracy tests (box, duck, a procedural car, a long-lens duck; 100 frames, 256 px) and on
  templeRing / templeSparseRing: error, refined focal and seconds per 100 frames side by side;
* SIFT and ALIKED+LightGlue side by side on the same synthetic clips (relative-rotation error
  median / p90 in degrees, registered share, seconds), and on templeRing when
  ../shared/realdata is present;
* stage timings per 100 frames (features, matching, mapping, robust adjustment, checks) for SIFT;
* next-10 sequential matching against exhaustive matching on the same clip.

* SfM seconds per 100 frames through the builder with K withheld, median and worst, on renders,
  the hard cases and the Middlebury rings (``--only-cost``).

    python benchmarks/bench_sfm.py --out benchmarks/results [--frames 40] [--only-intrinsics | --only-cost]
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
from builders.intrinsics import source_camera
from builders.pipeline import BuildConfig, process_clip
from builders.sfm import SfmJob, SfmOptions, run_sfm_isolated
from builders.synthetic import SyntheticClipSpec, render_clip

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


def _score(res, names, R_gt):
    reg = [n for n in names if n in res.R]
    if len(reg) < 2:
        return {"registered_share": len(reg) / len(names), "median_deg": None, "p90_deg": None}
    err = so3.pairwise_relative_errors_deg(res.rotations(reg), np.stack([R_gt[n] for n in reg]))
    return {"registered_share": len(reg) / len(names), "median_deg": float(np.median(err)), "p90_deg": float(np.percentile(err, 90))}


RENDERS = {"box": ("box", "photo:chelsea", 40.0), "duck": ("duck", "photo:astronaut", 40.0),
           "car": ("car:7", "photo:astronaut", 40.0), "duck_tele": ("duck", "photo:astronaut", 18.0),
           "globe": ("globe", "photo:astronaut", 40.0)}


def _middlebury(name: str):
    from builders.middlebury import read_par

    return read_par(REALDATA / "middlebury" / name)


def intrinsics_rows(tmp: Path, threads: int) -> list:
    """K given vs withheld on every clip of the accuracy tests."""
    import math

    rows = []
    for cid, (mesh, texture, fov) in RENDERS.items():
        distance = 3.2 * math.tan(math.radians(20.0)) / math.tan(math.radians(fov / 2))
        spec = SyntheticClipSpec(cid, mesh=mesh, texture=texture, frames=100, image_size=256, deg_per_frame=3.0,
                                 fov_deg=fov, distance=distance, seed=1)
        src = render_clip(spec, tmp / "src-k" / cid)
        K = json.loads((src / "meta.json").read_text())["K"]
        for mode in ("given", "withheld"):
            known = dict(fx=K[0][0], fy=K[1][1], cx=K[0][2], cy=K[1][2]) if mode == "given" else {}
            t = time.perf_counter()
            r = process_clip(Clip(f"{cid}-{mode}", str(src / "frames"), **known), tmp / "work-k",
                             BuildConfig(sfm=SfmOptions(num_threads=threads)))
            sfm_s = sum((r.get("sfm") or {}).get("timings_s", {}).values())
            g = r.get("gt_error_deg") or {}
            cam = r.get("camera") or {}
            rows.append({"clip": cid, "frames": 100, "K": mode, "status": r["status"], "reason": r.get("reason"),
                         "registered_share": g.get("registered_share"), "median_deg": g.get("median"), "p90_deg": g.get("p90"),
                         "focal_error": (cam["focal_refined_px"] / K[0][0] - 1) if cam.get("focal_refined_px") else None,
                         "sfm_s_per_100": sfm_s, "seconds": time.perf_counter() - t})
            print(json.dumps(rows[-1]))
    for name in ("templeRing", "templeSparseRing"):
        if not (REALDATA / "middlebury" / name).is_dir():
            continue
        root, names, Ks, Rs = _middlebury(name)
        K = Ks[names[0]]
        for mode in ("given", "withheld"):
            known = dict(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2]) if mode == "given" else {}
            t = time.perf_counter()
            res = run_sfm_isolated(SfmJob(root, names, source_camera(640, 480, **known), tmp / f"{name}-{mode}",
                                          SfmOptions(num_threads=threads)))
            wall = time.perf_counter() - t
            f = res.camera.get("focal_refined_px")
            rows.append({"clip": name, "frames": len(names), "K": mode, "status": "ok" if res.ok else "failed",
                         "reason": res.reason, **_score(res, names, Rs),
                         "focal_error": (f / K[0, 0] - 1) if f else None,
                         "sfm_s_per_100": sum(res.timings_s.values()) * 100 / len(names), "seconds": wall})
            print(json.dumps(rows[-1]))
        for mode in ("given", "withheld"):  # through the builder as a user runs it: no mask, crops of the frame
            known = dict(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2]) if mode == "given" else {}
            t = time.perf_counter()
            r = process_clip(Clip(f"{name}-{mode}", str(root), segmenter="none", **known), tmp / "work-k",
                             BuildConfig(sfm=SfmOptions(num_threads=threads)))
            files = sorted(p.name for p in root.iterdir() if p.suffix == ".png")
            reg = {files[f["frame_index"]]: np.asarray(f["R_sfm"]) for f in r.get("frames", []) if r["status"] != "failed"}
            score = {"registered_share": len(reg) / len(names), "median_deg": None, "p90_deg": None}
            if len(reg) >= 2:
                err = so3.pairwise_relative_errors_deg(np.stack(list(reg.values())), np.stack([Rs[n] for n in reg]))
                score.update(median_deg=float(np.median(err)), p90_deg=float(np.percentile(err, 90)))
            cam = r.get("camera") or {}
            rows.append({"clip": f"{name} (builder, no mask)", "frames": len(names), "K": mode, "status": r["status"],
                         "reason": r.get("reason"), **score,
                         "focal_error": (cam["focal_refined_px"] / K[0, 0] - 1) if cam.get("focal_refined_px") else None,
                         "sfm_s_per_100": sum((r.get("sfm") or {}).get("timings_s", {}).values()) * 100 / len(names),
                         "seconds": time.perf_counter() - t})
            print(json.dumps(rows[-1]))
    return rows


def intrinsics_table(rows: list) -> list:
    f = lambda v, fmt="{:.2f}": "-" if v is None else fmt.format(v)  # noqa: E731
    lines = ["| clip | frames | K | status | registered | median ° | p90 ° | focal error | SfM s / 100 frames |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['clip']} | {r['frames']} | {r['K']} | {r['status']} | {f(r['registered_share'], '{:.0%}')} | "
                     f"{f(r['median_deg'])} | {f(r['p90_deg'])} | {f(r['focal_error'], '{:+.1%}')} | {f(r['sfm_s_per_100'], '{:.1f}')} |")
    return lines


def cost_rows(tmp: Path, threads: int, frames: int = 100) -> list:
    """Seconds of SfM per 100 frames through the builder, K withheld, on the renders of the
    accuracy tests, the hard cases (:mod:`builders.hard_cases`, ``segmenter: none``) and the
    Middlebury rings (``segmenter: none``, SfM at the frames' own resolution)."""
    import math

    from builders.hard_cases import default_cases, write_hard_cases

    cfg = BuildConfig(sfm=SfmOptions(num_threads=threads))
    plain = BuildConfig.from_dict({"segmenter": "none", "sfm": {"num_threads": threads}})
    jobs = []
    for cid, (mesh, texture, fov) in RENDERS.items():
        distance = 3.2 * math.tan(math.radians(20.0)) / math.tan(math.radians(fov / 2))
        spec = SyntheticClipSpec(cid, mesh=mesh, texture=texture, frames=frames, image_size=256, deg_per_frame=3.0,
                                 fov_deg=fov, distance=distance, seed=1)
        jobs.append(("render", Clip(cid, str(render_clip(spec, tmp / "src" / cid) / "frames")), cfg, None))
    hard = write_hard_cases(tmp / "hard")
    for case in default_cases():
        jobs.append(("hard case", Clip(case.spec.clip_id, str(tmp / "hard" / case.spec.clip_id / "frames")), plain, None))
    for name in ("templeRing", "templeSparseRing", "dinoSparseRing"):
        if (REALDATA / "middlebury" / name).is_dir():
            root, names, _, Rs = _middlebury(name)
            jobs.append(("Middlebury", Clip(name, str(root)), plain, [Rs[n] for n in names]))
    del hard
    rows = []
    for kind, clip, config, truth in jobs:
        r = process_clip(clip, tmp / "work", config)
        n = r.get("num_source_frames") or 1
        err = (r.get("gt_error_deg") or {}).get("median")
        if truth is not None and r["frames"]:
            R = np.stack([f["R_sfm"] for f in r["frames"]])
            err = float(np.median(so3.pairwise_relative_errors_deg(R, np.stack([truth[f["frame_index"]] for f in r["frames"]]))))
        stages = {k: v * 100 / n for k, v in r.get("sfm", {}).get("timings_s", {}).items()}
        row = {"kind": kind, "clip": clip.clip_id, "frames": n, "status": r["status"], "reason": r.get("reason"),
               "registered": len(r["frames"]), "median_deg": err, "sfm_s_per_100": r["timings_s"].get("sfm", 0.0) * 100 / n,
               "stages_s_per_100": stages,
               "cut_refit_change_deg": ((r.get("camera") or {}).get("checks") or {}).get("cut_refit_change_deg")}
        rows.append(row)
        print(json.dumps(row))
    return rows


def cost_table(rows: list) -> list:
    f = lambda v, fmt="{:.2f}": "-" if v is None else fmt.format(v)  # noqa: E731
    lines = ["| set | clip | frames | status | registered | median ° | SfM s / 100 frames | features | matching | mapping "
             "| robust adjustment | checks |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        st = r["stages_s_per_100"]
        part = lambda key: sum(v for k, v in st.items() if key in k)  # noqa: E731
        lines.append(f"| {r['kind']} | {r['clip']} | {r['frames']} | {r['status']} | {r['registered']} | {f(r['median_deg'])} | "
                     f"{r['sfm_s_per_100']:.1f} | {part('features'):.1f} | {part('matching'):.1f} | {part('mapping'):.1f} | "
                     f"{part('robust_adjustment'):.1f} | {part('checks'):.1f} |")
    per = np.array([r["sfm_s_per_100"] for r in rows])
    lines += ["", f"SfM seconds per 100 frames over {len(rows)} clips: median {np.median(per):.1f}, worst {per.max():.1f} "
              f"({rows[int(per.argmax())]['clip']})"]
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--only-intrinsics", action="store_true", help="only the K given vs withheld comparison")
    parser.add_argument("--only-cost", action="store_true",
                        help="only SfM seconds per 100 frames through the builder, K withheld (renders, hard cases, Middlebury)")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.only_cost:
        with tempfile.TemporaryDirectory() as tmp:
            crows = cost_rows(Path(tmp), args.threads)
        (out / "sfm_cost.json").write_text(json.dumps(crows, indent=2))
        (out / "sfm_cost.md").write_text("\n".join(cost_table(crows)) + "\n")
        print("\n".join(cost_table(crows)))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        krows = intrinsics_rows(Path(tmp), args.threads)
    (out / "sfm_intrinsics.json").write_text(json.dumps(krows, indent=2))
    (out / "sfm_intrinsics.md").write_text("\n".join(intrinsics_table(krows)) + "\n")
    print("\n".join(intrinsics_table(krows)))
    if args.only_intrinsics:
        return 0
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
            camera = source_camera(256, 256, fx=K[0][0], fy=K[1][1], cx=K[0][2], cy=K[1][2])
            to_source = {}
            from PIL import Image

            side = Image.open(work / "sfm_images" / names[0]).size[0]  # the clip's SfM crop side
            for f in r["frames"]:
                x0, y0, x1, _ = f["bbox_xyxy"]
                to_source[f["name"]] = (side / (x1 - x0), x0, y0)
            R_gt = {f["name"]: np.asarray(f["R_gt"]) for f in r["frames"]}
            for features, matching in (("sift", "sequential"), ("sift", "exhaustive"), ("aliked+lightglue", "sequential")):
                # one pass, no fallback; "exhaustive" = every frame with every later frame
                opts = SfmOptions(features=features, num_threads=args.threads, exhaustive_max_frames=0,
                                  overlap=len(names) if matching == "exhaustive" else 10)
                t = time.perf_counter()
                res = run_sfm_isolated(SfmJob(work / "sfm_images", names, camera, tmp / f"sfm-{mesh}-{features}-{matching}",
                                              opts, work / "sfm_masks", to_source))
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
            temple, names, Ks, Rs = _middlebury("templeRing")
            K = Ks[names[0]]
            camera = source_camera(640, 480, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
            for features, fallback in (("sift", 0.0), ("sift", 0.9), ("aliked+lightglue", 0.9)):
                opts = SfmOptions(features=features, num_threads=args.threads, fallback_share=fallback)
                t = time.perf_counter()
                res = run_sfm_isolated(SfmJob(temple, names, camera, tmp / f"temple-{features}-{fallback}", opts))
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
