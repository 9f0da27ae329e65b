"""``make demo``: run the real pipeline on the embedded ``synthetic-mini`` recipe, then load the
release with ``acciturn_data.load``.

Clips are rendered with pybullet, segmented against the static background, cropped, posed by
pycolmap (SIFT, one child process per clip), QA-checked, written as a release, and calibrated
with a short CPU stage-1 run of the baseline.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional

import numpy as np

import acciturn_data
from acciturn_data import so3
from acciturn_data.verify import verify_release
from acciturn_data.writer import OWNERS, OutputError, check_output, read_json_dict

from .build import STATE_FILE, BuildLocked, _reset_work, _work_problem, build, work_lock

DEMO_ENTRIES = ("release", "release.partial", ".release.replaced-by-acciturn", "work")


def _demo_problem(out: Path) -> Optional[str]:
    """None when ``out`` holds only what an earlier demo wrote (its release and work folder)."""
    for entry in sorted(out.iterdir()):
        if entry.name not in DEMO_ENTRIES:
            return f"is not demo output (it holds {entry.name})"
        check = {"release": OWNERS["release"], "work": _work_problem}.get(entry.name, OWNERS["partial"])
        problem = check(entry)
        if problem:
            return f"is not demo output ({entry.name} {problem})"
    return None


def prepare_output(out: Path) -> None:
    """Make ``out`` ready for a fresh demo: new, empty, or an earlier demo's output, whose work
    folder is cleared (its release is replaced atomically by the build); anything else raises
    :class:`OutputError` and nothing is touched."""
    check_output(out, "demo", resume=True, owner=_demo_problem)
    work = out / "work"
    if work.exists():
        with work_lock(work):
            _reset_work(work, read_json_dict(work / STATE_FILE) or {})


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="demo-out", help="demo folder; an earlier demo's output there is replaced")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        prepare_output(out)
        return _run(out, args.workers)
    except (OutputError, BuildLocked) as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2


def _run(out: Path, workers: int) -> int:
    print("demo: building the synthetic-mini recipe (render → segment → crop → SfM → QA → stage 1 → calibration)")
    release = build("synthetic-mini", out / "release", workers=workers, work=out / "work", overwrite=True)
    print((out / "work" / "report" / "build_report.md").read_text())
    problems = verify_release(release)
    print(f"demo: verify: {'OK' if not problems else problems}")
    for split in ("train", "test"):
        ds = acciturn_data.load(split=split, source=release)
        if len(ds) == 0:
            print(f"demo: load(split={split!r}): no samples")
            continue
        R = ds.R_sfm()
        errs = []
        for vid in dict.fromkeys(ds.video_ids):
            idx = [i for i, v in enumerate(ds.video_ids) if v == vid]
            gt = np.stack([ds[i]["R_gt"] for i in idx])
            errs.append(so3.pairwise_relative_errors_deg(R[idx], gt))
        e = np.concatenate(errs)
        print(f"demo: load(split={split!r}): {len(ds)} samples from {len(set(ds.video_ids))} clips; SfM relative-rotation "
              f"error vs ground truth: median {np.median(e):.2f} deg, p90 {np.percentile(e, 90):.2f} deg")
    cal = acciturn_data.open_release(release).videos.to_pylist()
    print("demo: calibration error per clip (deg): " + ", ".join(
        f"{v['video_id']}={v['cali_err_deg']:.1f}" for v in cal if v["cali_err_deg"] is not None))
    print(f"demo: release in {release}; report in {out / 'work' / 'report'}")
    return 0 if not problems else 1


if __name__ == "__main__":
    raise SystemExit(main())
