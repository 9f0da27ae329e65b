"""Clip-finding throughput and accuracy on the generated long videos.

* throughput: seconds of video searched per second of wall time for the ``bench`` long video
  (640×480, 30 fps, H.264; decoding included), and for decoding alone (the analysis frames:
  every third frame scaled to 256 px), on this machine as it is (the target is at least 4× real
  time on 2 cores), and the CPU seconds the search took (all threads; less sensitive to other
  load on the machine);
* accuracy: share of the true turning segments found (IoU ≥ 0.7 in time), share of proposed
  seconds outside every true segment, and segments spanning a cut or fade, on the ``bench``
  video and on ``test`` videos of several seeds;
* memory: the process's peak resident set size after the search (the frames held are one
  window of analysis frames, ``FindParams.max_window_s``).

    python benchmarks/bench_clipfind.py --out benchmarks/results [--cache DIR] [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from builders.clipfind.find import FindParams, find_in_video  # noqa: E402
from builders.clipfind.frames import analysis_frames  # noqa: E402
from builders.longvideo import write_long_video  # noqa: E402


def _iou(a, b) -> float:
    inter = max(0.0, min(a[1], b[1]) - max(a[0], b[0]))
    union = max(a[1], b[1]) - min(a[0], b[0])
    return inter / union if union > 0 else 0.0


def score(truth: Dict[str, Any], segments: List[Dict[str, Any]]) -> Dict[str, Any]:
    """Detection scores of proposed ``segments`` against a long video's ``truth``."""
    true = [(s["start"], s["end"]) for s in truth["segments"]]
    prop = [(s["start"], s["end"]) for s in segments]
    found = sum(any(_iou(t, p) >= 0.7 for p in prop) for t in true)
    total = sum(b - a for a, b in prop)
    inside = sum(max(0.0, min(b, tb) - max(a, ta)) for a, b in prop for ta, tb in true)
    bounds = truth["cuts"] + [t for f in truth["fades"] for t in f]
    spanning = sum(any(a < t <= b for t in bounds) for a, b in prop)
    ratios = []
    for s in segments:
        best = max(truth["segments"], key=lambda t: _iou((t["start"], t["end"]), (s["start"], s["end"])))
        ratios.append(s["turn_deg"] / best["turn_deg"])
    return {"true_segments": len(true), "found": found, "found_share": found / len(true), "proposed": len(prop),
            "outside_share": (total - inside) / total if total else 0.0, "spanning_a_cut": spanning,
            "turn_estimate_over_true": [round(r, 3) for r in ratios]}


def _video(cache: Path, preset: str, seed: int):
    path = cache / f"{preset}-seed{seed}.mp4"
    if path.is_file() and path.with_suffix(".json").is_file():
        return path, json.loads(path.with_suffix(".json").read_text())
    v = write_long_video(path, seed=seed, preset=preset)
    return v.path, v.truth


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="benchmarks/results", help="folder for clipfind.json")
    ap.add_argument("--cache", default=None, help="folder for the generated videos (default <out>/clipfind-videos)")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2], help="seeds of the test-preset videos scored")
    args = ap.parse_args()
    out = Path(args.out)
    cache = Path(args.cache) if args.cache else out / "clipfind-videos"
    cache.mkdir(parents=True, exist_ok=True)
    p = FindParams()
    report: Dict[str, Any] = {"cpus": os.cpu_count(), "load_avg_1min_before": round(os.getloadavg()[0], 2),
                              "params": p.to_dict()}

    path, truth = _video(cache, "bench", 0)
    t0 = time.perf_counter()
    n = sum(1 for _ in analysis_frames(path, p.fps, p.max_side))
    decode_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    res = find_in_video(path, p)
    find_s, find_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    report["bench"] = {"video": str(path), "size": [truth["width"], truth["height"]], "fps": truth["fps"],
                       "duration_s": truth["duration_s"], "analysis_frames": n,
                       "decode_s": round(decode_s, 2), "decode_x_real_time": round(truth["duration_s"] / decode_s, 2),
                       "find_s": round(find_s, 2), "find_x_real_time": round(truth["duration_s"] / find_s, 2),
                       "find_cpu_s": round(find_cpu_s, 2), "video_s_per_cpu_s": round(truth["duration_s"] / find_cpu_s, 2),
                       "status": res.status, **score(truth, res.segments)}
    report["test_videos"] = []
    for seed in args.seeds:
        vpath, vtruth = _video(cache, "test", seed)
        t0 = time.perf_counter()
        r = find_in_video(vpath, p, progress=False)
        report["test_videos"].append({"seed": seed, "duration_s": vtruth["duration_s"],
                                      "find_s": round(time.perf_counter() - t0, 2), **score(vtruth, r.segments)})
    report["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "clipfind.json").write_text(json.dumps(report, indent=1))
    b = report["bench"]
    print(f"bench {b['size'][0]}x{b['size'][1]} {b['fps']} fps, {b['duration_s']:.1f} s: find {b['find_s']:.1f} s "
          f"({b['find_x_real_time']:.1f}x real time, {b['find_cpu_s']:.1f} CPU s; decoding alone {b['decode_x_real_time']:.1f}x), "
          f"found {b['found']}/{b['true_segments']}, outside {b['outside_share']:.1%}, spanning a cut {b['spanning_a_cut']}")
    for t in report["test_videos"]:
        print(f"test seed {t['seed']}: found {t['found']}/{t['true_segments']}, outside {t['outside_share']:.1%}, "
              f"spanning a cut {t['spanning_a_cut']}, {t['find_s']:.1f} s")
    print(f"peak RSS {report['peak_rss_mib']} MiB; results: {out / 'clipfind.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
