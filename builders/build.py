"""``acciturn build CLIPS_OR_RECIPE --out DIR``: clips → per-clip work → release (+ global steps).

Work folder (default ``<out>.work``): ``state.json`` (the configuration's sha256 and each clip's
status), one folder per clip (see :mod:`builders.pipeline`), ``sources/`` for rendered recipe
clips, and ``report/`` (``build_report.json``/``.md`` and plots). A killed build resumes where
it stopped: clips with a ``result.json`` are not redone, an unfinished clip is started over,
and the release is rewritten from the results, so it is byte-identical to an uninterrupted
build (SfM runs single-threaded per clip with a fixed seed for that reason; parallelism comes
from ``--workers``). One failed clip is recorded with its reason and the build goes on.

Executors: ``local`` (a process pool of ``--workers``) or ``ray`` (the same per-clip task as a
Ray remote function; ``ray.init`` is called with ``num_cpus=--workers`` unless Ray is already
initialised or ``RAY_ADDRESS`` points at a cluster).

Global steps: with ``stage1`` in the recipe (or ``--stage1-config``), stage 1 of the baseline is
trained on the built clips and the release is calibrated with it; otherwise the release is
written with ``calibrated: false``.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import hashlib
import json
import multiprocessing as mp
import os
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
from tqdm import tqdm

from acciturn_data.writer import FrameSample, VideoEntry, canonical_json, write_atomic, write_release

from .clips import Clip, read_clip_list
from .pipeline import BuildConfig, process_clip

RECIPES_DIR = Path(__file__).resolve().parent / "recipes"


def _recipe_clips(recipe: Dict[str, Any], work: Path, clips_file: Optional[str]) -> List[Clip]:
    if recipe.get("synthetic"):
        from .synthetic import SyntheticClipSpec, render_clip

        clips = []
        for spec_d in tqdm(recipe["synthetic"], desc="rendering", unit="clip", disable=None):
            spec = SyntheticClipSpec(**{k: v for k, v in spec_d.items() if k != "split"})
            folder = work / "sources" / spec.clip_id
            if not (folder / "meta.json").exists():
                render_clip(spec, folder)
            K = json.loads((folder / "meta.json").read_text())["K"]
            clips.append(Clip(spec.clip_id, str(folder / "frames"), category=spec.category, split=spec_d.get("split", "train"),
                              source_url=f"synthetic://{spec.clip_id}", license="CC0-1.0",
                              fx=K[0][0], fy=K[1][1], cx=K[0][2], cy=K[1][2]))
        return clips
    if not clips_file:
        raise ValueError(f"recipe {recipe['name']} needs a clip list with the clip boundaries (--clips FILE); "
                         f"its sources are: {', '.join(recipe.get('sources', []))}")
    return read_clip_list(clips_file)


def load_recipe(name_or_path: str) -> Optional[Dict[str, Any]]:
    path = Path(name_or_path)
    if path.suffix == ".json" and path.is_file():
        return json.loads(path.read_text())
    candidate = RECIPES_DIR / f"{name_or_path}.json"
    return json.loads(candidate.read_text()) if candidate.is_file() else None


def _run(clips: List[Clip], work: Path, cfg: BuildConfig, workers: int, executor: str) -> None:
    pending = [c for c in clips if not (work / c.clip_id / "result.json").exists()]
    state_path = work / "state.json"

    def record(result: Dict[str, Any]) -> None:
        state = json.loads(state_path.read_text())
        state["clips"][result["clip_id"]] = {"status": result["status"], "reason": result.get("reason")}
        write_atomic(state_path, json.dumps(state, indent=1))

    bar = tqdm(total=len(clips), initial=len(clips) - len(pending), desc="clips", unit="clip", disable=None)
    if executor == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     **({"address": os.environ["RAY_ADDRESS"]} if os.environ.get("RAY_ADDRESS") else {}))
        task = ray.remote(num_cpus=1)(process_clip)
        refs = [task.remote(c, str(work), cfg) for c in pending]
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            record(ray.get(done[0]))
            bar.update(1)
    elif workers <= 1:
        for c in pending:
            record(process_clip(c, work, cfg))
            bar.update(1)
    else:
        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(process_clip, c, work, cfg) for c in pending]
            for f in cf.as_completed(futures):
                record(f.result())
                bar.update(1)
    bar.close()


def _entries(clips: List[Clip], work: Path) -> List[VideoEntry]:
    entries = []
    for c in clips:
        r = json.loads((work / c.clip_id / "result.json").read_text())
        sfm = r.get("sfm", {})
        common = dict(video_id=c.clip_id, split=c.split, category=c.category, source_url=c.source_url, license=c.license,
                      num_source_frames=r.get("num_source_frames", 0), intrinsics_estimated=r.get("intrinsics_estimated", False))
        if r["status"] != "ok":
            entries.append(VideoEntry(**common, status=r["status"], failure_reason=r["reason"],
                                      sfm_registered=sfm.get("registered"), sfm_num_points3d=sfm.get("num_points3d"),
                                      sfm_mean_reproj_error_px=sfm.get("mean_reproj_error_px")))
            continue
        frames = []
        for f in r["frames"]:
            stem = f"{f['frame_index']:06d}"
            frames.append(FrameSample(frame_index=f["frame_index"], jpeg=(work / c.clip_id / "crops" / f"{stem}.jpg").read_bytes(),
                                      mask_png=(work / c.clip_id / "crops" / f"{stem}.mask.png").read_bytes(),
                                      R_sfm=np.asarray(f["R_sfm"]), R_gt=None if f["R_gt"] is None else np.asarray(f["R_gt"]),
                                      K=np.asarray(f["K"]), bbox_xyxy=f["bbox_xyxy"]))
        entries.append(VideoEntry(**common, frames=frames, sfm_registered=sfm["registered"],
                                  sfm_num_points3d=sfm["num_points3d"], sfm_mean_reproj_error_px=sfm["mean_reproj_error_px"]))
    return entries


def build(source: str, out: "str | Path", *, workers: int = 1, executor: str = "local", work: Optional["str | Path"] = None,
          clips_file: Optional[str] = None, stage1_config: Optional[str] = None, overwrite: bool = True) -> Path:
    """Build a release from a recipe name/file or a clip list; returns the release path."""
    out = Path(out)
    work = Path(work) if work else out.with_name(out.name + ".work")
    work.mkdir(parents=True, exist_ok=True)
    recipe = load_recipe(source)
    if recipe is None:
        recipe = {"name": Path(source).stem.replace(".", "-"), "version": "0.1.0", "config": {}}
        clips_file = clips_file or source
    cfg = BuildConfig.from_dict(recipe.get("config", {}))
    clips = _recipe_clips(recipe, work, clips_file)
    stage1 = stage1_config or recipe.get("stage1")
    config = {"recipe": recipe.get("name"), "build": asdict(cfg), "stage1": stage1,
              "clips": [dict(asdict(c), path=os.path.relpath(c.path, work)) for c in clips]}
    config_sha = hashlib.sha256(canonical_json(config)).hexdigest()
    state_path = work / "state.json"
    if state_path.exists():
        state = json.loads(state_path.read_text())
        if state["config_sha256"] != config_sha:
            raise ValueError(f"{work}: holds a build with another configuration; use another --work folder or delete it")
    else:
        state_path.write_text(json.dumps({"config_sha256": config_sha, "clips": {}}, indent=1))
    _run(clips, work, cfg, workers, executor)
    entries = _entries(clips, work)
    name, version = recipe.get("name", "acciturn"), recipe.get("version", "0.1.0")
    if stage1 and any(e.status == "ok" for e in entries):
        release = _calibrated(entries, work, out, name, version, config, stage1, recipe.get("license"))
    else:
        release = write_release(out, entries, name=name, version=version, build_config=config,
                                license=recipe.get("license"), overwrite=overwrite)
    from .report import write_report

    write_report(work / "report", clips, work, release)
    return release


def _calibrated(entries, work: Path, out: Path, name: str, version: str, config: Dict[str, Any], stage1: Any,
                license: Optional[str]) -> Path:
    """Global steps: stage-1 training on the uncalibrated release, then its calibration."""
    from acciturn_data.baseline.calibrate import calibrate_release, predict_release
    from acciturn_data.baseline.train import TrainConfig, train
    from acciturn_data.writer import sha256_file

    raw = write_release(work / "release-uncalibrated", entries, name=name, version=version, build_config=config,
                        license=license, overwrite=True)
    cfg = TrainConfig.from_file(stage1 if isinstance(stage1, str) else None, stage1 if isinstance(stage1, dict) else None)
    run = work / "stage1"
    ckpt = train("stage1", str(raw), run, cfg)
    preds = predict_release(ckpt, str(raw), split=None)
    if out.exists():
        shutil.rmtree(out)
    return calibrate_release(str(raw), out, preds, version=version, checkpoint_sha256=sha256_file(ckpt))


def register(sub: Any) -> None:
    """``acciturn build`` (entry point ``acciturn.commands``)."""
    p = sub.add_parser("build", help="build a release from a clip list or a recipe (synthetic-mini, acciturn-cars-v1)")
    p.add_argument("source", help="recipe name or .json file, or a clip list (.csv / .jsonl)")
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--executor", choices=["local", "ray"], default="local")
    p.add_argument("--work", default=None, help="work folder (default <out>.work)")
    p.add_argument("--clips", default=None, help="clip list for recipes that need one")
    p.add_argument("--stage1-config", default=None, help="train stage 1 and calibrate (config name or file)")

    def run(args: argparse.Namespace) -> int:
        release = build(args.source, args.out, workers=args.workers, executor=args.executor, work=args.work,
                        clips_file=args.clips, stage1_config=args.stage1_config)
        report = Path(args.work or Path(args.out).with_name(Path(args.out).name + ".work")) / "report" / "build_report.md"
        print(report.read_text())
        print(f"release: {release}\nreport: {report}")
        return 0

    p.set_defaults(func=run)
