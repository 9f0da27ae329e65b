"""``make demo``: run the real pipeline on the embedded ``synthetic-mini`` recipe, then load the
release with ``acciturn_data.load``.

Clips are rendered with pybullet, segmented against the static background, cropped, posed by
pycolmap (SIFT, one child process per clip), QA-checked, written as a release, and calibrated
with a short CPU stage-1 run of the baseline. One clip (``expected_failures`` in the recipe) is
plain-coloured on purpose, to show how a clip that SfM cannot pose is recorded.

The terminal shows the progress bars and a summary; native log output (pycolmap, pybullet) and
Python warnings go to ``<out>/demo.log``.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

import acciturn_data
from acciturn_data import so3
from acciturn_data.verify import verify_release
from acciturn_data.atomic import read_json_dict
from acciturn_data.errors import AcciturnError
from acciturn_data.partition import group_positions
from acciturn_data.outputs import OWNERS, check_output

from .build import RECIPES_DIR, STATE_FILE, _reset_work, _work_problem, build, work_lock
from .terminal import folder_size, log_problem, native_output_to

DEMO_ENTRIES = ("release", "release.partial", ".release.replaced-by-acciturn", "work", "demo.log")
RECIPE = "synthetic-mini"
GOOD_CALI_ERR_DEG = 7.0


def _demo_problem(out: Path) -> Optional[str]:
    """None when ``out`` holds only what an earlier demo wrote (its release, work folder and log)."""
    if out.is_symlink() or not out.is_dir():
        return "is a file, not a folder"
    for entry in sorted(out.iterdir()):
        if entry.name not in DEMO_ENTRIES:
            return f"is not demo output (it holds {entry.name})"
        check = {"release": OWNERS["release"], "work": _work_problem, "demo.log": log_problem}.get(entry.name,
                                                                                                   OWNERS["partial"])
        problem = check(entry)
        if problem:
            return f"is not demo output ({entry.name} {problem})"
    return None


def prepare_output(out: Path) -> None:
    """Make ``out`` ready for a fresh demo: new, empty, or an earlier demo's output, whose work
    folder is cleared (its release is replaced atomically by the build); anything else raises
    :class:`~acciturn_data.outputs.OutputError` and nothing is touched."""
    check_output(out, "demo", resume=True, owner=_demo_problem)
    work = out / "work"
    if work.exists():
        with work_lock(work):
            _reset_work(work, read_json_dict(work / STATE_FILE) or {})


def demo_scale_note(n_train_clips: int) -> str:
    """What the demo's calibration errors mean at its scale: stage 1 trained on ``n_train_clips``
    clips memorises them, so their ``cali_err_deg`` measures that fit, not whether their SfM is
    right; ``make bench-method`` measures the filter at a scale where it carries signal."""
    clips = f"{n_train_clips} training clip{'s' if n_train_clips != 1 else ''}"
    return (f"demo: at demo scale these calibration errors say little about SfM quality: stage 1 trained on only {clips}\n"
            "      and memorises each of them, so a low cali_err_deg on a training clip means the network fits that\n"
            "      clip, not that its SfM is right (a test clip is calibrated by a network that never saw it, so its\n"
            "      error is larger). Whether cali_err_deg tells wrong SfM from right is measured by `make bench-method`\n"
            "      (clips with corrupted SfM, docs/benchmarks.md, \"Method experiment\").")


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def main(argv: Optional[List[str]] = None) -> int:
    """``python -m builders.demo [--out DIR] [--workers N]`` (what ``make demo`` runs). A mistake
    (an ``--out`` that is a file or a foreign folder, a build holding the work folder) prints one
    line, ``demo: error: ...``, and exits with status 2; ``--debug`` shows the traceback."""
    parser = argparse.ArgumentParser(prog="python -m builders.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="demo-out", help="demo folder; an earlier demo's output there is replaced")
    parser.add_argument("--workers", type=int, default=2, help="clips built at the same time (default 2)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        prepare_output(out)
        out.mkdir(parents=True, exist_ok=True)
        return _run(out, args.workers)
    except (AcciturnError, OSError, ValueError) as exc:
        if args.debug:
            raise
        text = " ".join(line.strip() for line in (str(exc) or type(exc).__name__).splitlines() if line.strip())
        print(f"demo: error: {text}", file=sys.stderr)
        return 2


def _recipe() -> Dict[str, Any]:
    return json.loads((RECIPES_DIR / f"{RECIPE}.json").read_text())


def _run(out: Path, workers: int) -> int:
    recipe = _recipe()
    expected = recipe.get("expected_failures", {})
    log = out / "demo.log"
    print(f"demo: building the {RECIPE} recipe: {len(recipe['synthetic'])} rendered clips → segment → crop → SfM → QA "
          "→ stage 1 → calibration")
    for clip_id, why in expected.items():
        print(f"demo: {clip_id} is meant to fail: {why}")
    print(f"demo: native log output goes to {log}")
    import torch

    torch.set_num_threads(1)  # 1 thread trained faster than 2 on a shared 2-core machine
    with native_output_to(log):
        release = build(RECIPE, out / "release", workers=workers, work=out / "work", overwrite=True)
    problems = verify_release(release)
    print(f"\ndemo: verify: {'OK, every file matches its checksum' if not problems else problems}")
    ds_all = acciturn_data.load(split=None, source=release)
    R = ds_all.R_sfm()
    sfm_err: Dict[str, float] = {}
    for vid, idx in group_positions(ds_all.video_ids).items():
        gt = np.stack([ds_all[i]["R_gt"] for i in idx])
        sfm_err[vid] = float(np.median(so3.pairwise_relative_errors_deg(R[idx], gt)))
    videos = acciturn_data.open_release(release).videos.to_pylist()
    print("\ndemo: clips")
    print(f"  {'clip':<16}{'category':<10}{'split':<7}{'status':<10}{'frames':>7}{'SfM err':>9}{'cali err':>10}")
    for v in videos:
        n = v.get("num_frames") or sum(1 for x in ds_all.video_ids if x == v["video_id"])
        sfm = f"{sfm_err[v['video_id']]:.2f}°" if v["video_id"] in sfm_err else "–"
        cali = f"{v['cali_err_deg']:.1f}°" if v.get("cali_err_deg") is not None else "–"
        line = f"  {v['video_id']:<16}{v['category']:<10}{v['split']:<7}{v['status']:<10}{n:>7}{sfm:>9}{cali:>10}"
        if v["status"] != "ok":
            line += f"   {'(expected) ' if v['video_id'] in expected else ''}{v.get('failure_reason') or ''}"
        print(line)
    good = [v for v in videos if v["status"] == "ok"]
    within = [v for v in good if v["cali_err_deg"] is not None and v["cali_err_deg"] <= GOOD_CALI_ERR_DEG]
    print("\n  SfM err: median error of the clip's SfM relative rotations R_i R_jᵀ against the renders' ground truth\n"
          "           (degrees; under 2° is a good reconstruction).\n"
          "  cali err: cali_err_deg, the mean angle between the stage-1 network's pose of each frame and the clip's\n"
          "           SfM pose after the best single rotation per clip (degrees). With a stage-1 network trained on\n"
          f"           many clips, ≤ {GOOD_CALI_ERR_DEG:.0f}° marks a clean clip (the paper trains stage 2 on those) and "
          "above 25° is\n"
          "           typically a front/rear confusion.")
    n_train = sum(1 for v in good if v["split"] == "train")
    print(f"\ndemo: {len(within)} of {len(good)} posed clips have cali_err_deg ≤ {GOOD_CALI_ERR_DEG:.0f}°")
    print(demo_scale_note(n_train))
    for split in ("train", "test"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = acciturn_data.load(split=split, max_cali_err=GOOD_CALI_ERR_DEG, source=release)
        print(f"demo: acciturn_data.load(split={split!r}, max_cali_err={GOOD_CALI_ERR_DEG:.0f}) → {len(ds)} samples "
              f"from {len(set(ds.video_ids))} clips")
    work = out / "work"
    manifest = acciturn_data.open_release(release).manifest
    parent = (manifest.get("parent") or {}).get("version")
    print(f"\ndemo: release {release}: version {manifest.get('version')}"
          + (f" (calibrated; its uncalibrated parent {parent} is in {work / 'release-uncalibrated'})" if parent else "")
          + f", {_mb(folder_size(release))}; build report {work / 'report' / 'build_report.md'}")
    print(f"demo: work folder {work}: {_mb(folder_size(work))} of renders, crops and SfM models, not needed to use the "
          f"release; remove it with: rm -rf {work}   (everything: rm -rf {out})")
    return 0 if not problems else 1


if __name__ == "__main__":
    raise SystemExit(main())
