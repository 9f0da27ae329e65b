"""``acciturn build CLIPS_OR_RECIPE --out DIR``: clips → per-clip work → release (+ global steps).

Work folder (default ``<out>.work``): ``state.json`` (the configuration's sha256 and each clip's
status), one folder per clip (see :mod:`builders.pipeline`), ``sources/`` for rendered recipe
clips, ``report/`` (``build_report.json``/``.md`` and plots) and, for ``acciturn build``, ``build.log``
(what pycolmap and the child processes print). A killed build resumes where
it stopped: clips with a ``result.json`` are not redone, an unfinished clip is started over,
and the release is rewritten from the results, so it is byte-identical to an uninterrupted
build (SfM runs single-threaded per clip with a fixed seed for that reason; parallelism comes
from ``--workers``). One failed clip is recorded with its reason and the build goes on.

Outputs: an existing ``--out`` is replaced only when it is a release this library wrote and
``--overwrite`` is given; a foreign folder, or an output inside or above an input, is refused
before any work starts. One build at a time: ``build.lock`` in the work folder is an OS file
lock (released when its process ends, even when killed); a second build on the same work folder
exits with an error naming the holder's pid and host (``build.lock.json``).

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
import contextlib
import datetime
import json
import multiprocessing as mp
import os
import shutil
import socket
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, Iterator, List, Optional

import filelock

from acciturn_data.errors import AcciturnError, ConfigError
from acciturn_data.atomic import canonical_json, read_json_dict, write_json_atomic
from acciturn_data.hashing import sha256_bytes
from acciturn_data.outputs import OutputError, check_output

from .arguments import positive_int
from acciturn_data.progress import bar as progress_bar
from acciturn_data.writer import VideoEntry, write_release

from .clips import Clip, read_clip_list
from .process import die_with_parent

if TYPE_CHECKING:  # the per-clip pipeline (scipy, pycolmap) is imported when a build runs, not by `acciturn --help`
    from .pipeline import BuildConfig

RECIPES_DIR = Path(__file__).resolve().parent / "recipes"
STATE_FILE = "state.json"
LOCK_FILE = "build.lock"
HOLDER_FILE = "build.lock.json"
LOG_FILE = "build.log"  # native output of `acciturn build` (pycolmap, child processes)


def _recipe_clips(recipe: Dict[str, Any], work: Path, clips_file: Optional[str]) -> List[Clip]:
    if recipe.get("synthetic"):
        from .synthetic import SyntheticClipSpec, render_clip

        clips = []
        withheld = recipe.get("intrinsics", "given") == "withheld"  # build as for a web video: K unknown
        for i, spec_d in enumerate(progress_bar(recipe["synthetic"], desc="rendering", unit="clip")):
            spec = SyntheticClipSpec.from_dict(spec_d, f"synthetic[{i}]")
            folder = work / "sources" / spec.clip_id
            if not (folder / "meta.json").exists():
                render_clip(spec, folder)
            K = json.loads((folder / "meta.json").read_text())["K"]
            known = {} if withheld else dict(fx=K[0][0], fy=K[1][1], cx=K[0][2], cy=K[1][2])
            clips.append(Clip(spec.clip_id, str(folder / "frames"), category=spec.category, split=spec_d.get("split", "train"),
                              source_url=f"synthetic://{spec.clip_id}", license="CC0-1.0", **known))
        return clips
    if not clips_file:
        raise ValueError(f"recipe {recipe['name']} needs a clip list with the clip boundaries (--clips FILE); "
                         f"its sources are: {', '.join(recipe.get('sources', []))}")
    return read_clip_list(clips_file)


def load_recipe(name_or_path: str) -> Optional[Dict[str, Any]]:
    """A recipe by file or shipped name (None when neither); a ``generator`` recipe is expanded
    into its clip list (see :mod:`builders.synthetic_cars`)."""
    path = Path(name_or_path)
    if not (path.suffix == ".json" and path.is_file()):
        path = RECIPES_DIR / f"{name_or_path}.json"
        if not path.is_file():
            return None
    recipe = json.loads(path.read_text())
    if "generator" in recipe:
        from .synthetic_cars import expand_recipe

        recipe = expand_recipe(recipe, str(path))
    return recipe


def _run(clips: List[Clip], work: Path, cfg: BuildConfig, workers: int, executor: str) -> None:
    from .pipeline import process_clip

    pending = [c for c in clips if not (work / c.clip_id / "result.json").exists()]
    state_path = work / STATE_FILE

    def record(result: Dict[str, Any]) -> None:
        state = json.loads(state_path.read_text())
        state["clips"][result["clip_id"]] = {"status": result["status"], "reason": result.get("reason")}
        write_json_atomic(state_path, state, indent=1)

    bar = progress_bar(total=len(clips), initial=len(clips) - len(pending), desc="clips", unit="clip")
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
        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=die_with_parent,
                                    initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(process_clip, c, work, cfg) for c in pending]
            for f in cf.as_completed(futures):
                record(f.result())
                bar.update(1)
    bar.close()


def _entries(clips: List[Clip], work: Path) -> List[VideoEntry]:
    from .records import frame_sample

    entries = []
    for c in clips:
        r = json.loads((work / c.clip_id / "result.json").read_text())
        sfm = r.get("sfm", {})
        camera, qa = r.get("camera") or {}, r.get("qa") or {}
        common = dict(video_id=c.clip_id, split=c.split, category=c.category, source_url=c.source_url, license=c.license,
                      num_source_frames=r.get("num_source_frames", 0), intrinsics_estimated=r.get("intrinsics_estimated", False),
                      focal_source=camera.get("focal_source"), focal_prior_px=camera.get("focal_prior_px"),
                      focal_refined_px=camera.get("focal_refined_px"), qa_fov_deg=qa.get("fov_deg"),
                      qa_step_half_ratio=qa.get("step_half_ratio"),
                      qa_focal_perturb_turn_change=qa.get("focal_perturb_turn_change"),
                      qa_given_focal_free_ratio=qa.get("given_focal_free_ratio"),
                      frames_unregistered=r.get("frames_unregistered"), frames_inconsistent=r.get("frames_inconsistent"),
                      qa_failed_check=qa.get("failed_check"),
                      qa_turn_span_deg=qa.get("turn_span_deg"), qa_turn_path_ratio=qa.get("turn_path_ratio"),
                      qa_fixed_focal_error_ratio=qa.get("fixed_focal_error_ratio"),
                      qa_fixed_focal_chi2=qa.get("fixed_focal_chi2"))
        if r["status"] != "ok":
            entries.append(VideoEntry(**common, status=r["status"], failure_reason=r["reason"],
                                      sfm_registered=sfm.get("registered"), sfm_num_points3d=sfm.get("num_points3d"),
                                      sfm_mean_reproj_error_px=sfm.get("mean_reproj_error_px")))
            continue
        crops = work / c.clip_id / "crops"
        frames = [frame_sample(f, (crops / f"{f['frame_index']:06d}.jpg").read_bytes(),
                               (crops / f"{f['frame_index']:06d}.mask.png").read_bytes()) for f in r["frames"]]
        entries.append(VideoEntry(**common, frames=frames, sfm_registered=sfm["registered"],
                                  sfm_num_points3d=sfm["num_points3d"], sfm_mean_reproj_error_px=sfm["mean_reproj_error_px"]))
    return entries


def build(source: str, out: "str | Path", *, workers: int = 1, executor: str = "local", work: Optional["str | Path"] = None,
          clips_file: Optional[str] = None, stage1_config: Optional[str] = None, overwrite: bool = False,
          native_log: bool = False) -> Path:
    """Build a release from a recipe name/file or a clip list; returns the release path.

    ``out`` must be new, empty, or (with ``overwrite``) a release this library wrote; the work
    folder must be new, empty, or a work folder of ours (resumed when its configuration matches,
    started over with ``overwrite`` when it does not). Neither may be inside or above an input
    or each other. One build at a time holds the work folder (:func:`work_lock`). With
    ``native_log`` what native code and child processes print (pycolmap's log lines) and Python
    warnings go to ``<work>/build.log`` (:data:`LOG_FILE`), while progress bars stay on the terminal.
    """
    out = Path(out)
    work = Path(work) if work else out.with_name(out.name + ".work")
    recipe = load_recipe(source)
    if recipe is None:
        recipe = {"name": Path(source).stem.replace(".", "-"), "version": "0.1.0", "config": {}}
        clips_file = clips_file or source
    if _overlap(out, work):
        raise OutputError(f"{out}: the release and the work folder {work} overlap; give --work outside --out")
    list_files = [p for p in (source, clips_file) if p and Path(p).is_file()]
    check_output(out, "release", overwrite=overwrite, inputs=list_files)
    check_output(work, "work", resume=True, owner=_work_problem, inputs=list_files)
    if clips_file and not recipe.get("synthetic"):  # a bad clip list fails before the work folder exists
        check_output(out, "release", overwrite=overwrite, inputs=[c.path for c in read_clip_list(clips_file)])
    from .pipeline import BuildConfig

    cfg = BuildConfig.from_dict(recipe.get("config", {}), f"{source}: config")
    if "corrupt" in recipe:  # a bad setting fails before any work
        from .corrupt import check_spec

        check_spec(recipe["corrupt"], source)
    work.mkdir(parents=True, exist_ok=True)
    with work_lock(work):
        if not native_log:
            return _build_locked(recipe, out, work, cfg, workers, executor, clips_file, stage1_config, overwrite)
        from .terminal import native_output_to

        with native_output_to(work / LOG_FILE, append=True):
            return _build_locked(recipe, out, work, cfg, workers, executor, clips_file, stage1_config, overwrite)


def _overlap(a: Path, b: Path) -> bool:
    a, b = a.resolve(), b.resolve()
    return a == b or a in b.parents or b in a.parents


def _work_problem(work: Path) -> Optional[str]:
    """None when ``work`` is a build work folder of ours (a state file, or a build holding it)."""
    state = read_json_dict(work / STATE_FILE)
    if (state is not None and "config_sha256" in state) or (work / LOCK_FILE).exists():
        return None
    return "is not an acciturn build work folder (no state.json written by acciturn build)"


_WORK_NAMES = {STATE_FILE, LOG_FILE, "sources", "report", "stage1", "corruption.json", "release-uncalibrated", "release-uncalibrated.partial",
               ".release-uncalibrated.replaced-by-acciturn"}


def _reset_work(work: Path, state: Dict[str, Any]) -> None:
    """Remove what an earlier build with another configuration left in ``work`` (ours only: any
    entry a build does not write stops the reset before anything is deleted)."""
    ours = _WORK_NAMES | set(state.get("clip_ids", [])) | set(state.get("clips", {}))
    entries = [p for p in work.iterdir() if p.name not in (LOCK_FILE, HOLDER_FILE)]
    clip_like = {p.name for p in entries if p.is_dir() and any((p / n).exists() for n in ("result.json", "crops", "traceback.txt"))}
    foreign = sorted(p.name for p in entries if p.name not in ours | clip_like)
    if foreign:
        raise OutputError(f"{work}: holds {foreign[0]}, which a build does not write; refusing to start the work folder over "
                          "(give another --work)")
    for p in entries:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


class BuildLocked(AcciturnError, RuntimeError):
    """Another build holds the work folder."""


@contextlib.contextmanager
def work_lock(work: Path) -> Iterator[None]:
    """Hold ``<work>/build.lock`` (an OS file lock, released when the process ends, even when
    killed) for the duration; the holder's pid, host and start time are in ``build.lock.json``.
    A second build on the same folder raises :class:`BuildLocked` naming the holder."""
    lock = filelock.FileLock(str(work / LOCK_FILE))
    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        holder = None
        for _ in range(20):  # the holder writes its record right after locking
            holder = read_json_dict(work / HOLDER_FILE)
            if holder:
                break
            time.sleep(0.05)
        who = (f"pid {holder.get('pid')} on {holder.get('host')}, started {holder.get('started')}" if holder
               else "holder not recorded")
        raise BuildLocked(f"{work}: another build is running in this work folder ({who}); wait for it to end "
                          "or give another --work") from None
    try:
        write_json_atomic(work / HOLDER_FILE, {"pid": os.getpid(), "host": socket.gethostname(),
                                               "started": datetime.datetime.now().isoformat(timespec="seconds")}, indent=None)
        yield
    finally:
        (work / HOLDER_FILE).unlink(missing_ok=True)
        lock.release()


def _build_locked(recipe: Dict[str, Any], out: Path, work: Path, cfg: BuildConfig, workers: int, executor: str,
                  clips_file: Optional[str], stage1_config: Optional[str], overwrite: bool) -> Path:
    clips = _recipe_clips(recipe, work, clips_file)
    sources = work / "sources"
    inputs = [c.path for c in clips if not _overlap(Path(c.path), sources)]
    check_output(out, "release", overwrite=overwrite, inputs=inputs)
    for path in inputs:
        if _overlap(work, Path(path)):
            raise OutputError(f"{work}: the work folder overlaps the input {path}; give --work outside the inputs")
    stage1 = stage1_config or recipe.get("stage1")
    config = {"recipe": recipe.get("name"), "build": asdict(cfg), "stage1": stage1,
              "clips": [dict(asdict(c), path=os.path.relpath(c.path, work)) for c in clips]}
    config_sha = sha256_bytes(canonical_json(config))
    state_path = work / STATE_FILE
    state = read_json_dict(state_path)
    if state is not None and state.get("config_sha256") != config_sha:
        if not overwrite:
            raise OutputError(f"{work}: holds a build with another configuration; pass --overwrite to start it over, "
                              "or give another --work")
        _reset_work(work, state)
        state = None
    if state is None:
        write_json_atomic(state_path, {"config_sha256": config_sha, "clip_ids": [c.clip_id for c in clips], "clips": {}},
                          indent=1)
    _run(clips, work, cfg, workers, executor)
    entries = _entries(clips, work)
    if recipe.get("corrupt") is not None:  # after SfM and QA; not part of the per-clip work's sha
        from .corrupt import corrupt_entries

        entries, corruption = corrupt_entries(entries, recipe["corrupt"])
        config = dict(config, corruption=corruption)
        write_json_atomic(work / "corruption.json", corruption, indent=1)
    name, version = recipe.get("name", "acciturn"), recipe.get("version", "0.1.0")
    if stage1 and any(e.status == "ok" for e in entries):
        release = _calibrated(entries, work, out, name, version, config, stage1, recipe.get("license"), overwrite)
    else:
        release = write_release(out, entries, name=name, version=version, build_config=config,
                                license=recipe.get("license"), overwrite=overwrite)
    from .report import write_report

    write_report(work / "report", clips, work, release)
    return release


def _calibrated(entries, work: Path, out: Path, name: str, version: str, config: Dict[str, Any], stage1: Any,
                license: Optional[str], overwrite: bool = False) -> Path:
    """Global steps: stage-1 training on the uncalibrated release, then its calibration."""
    from acciturn_data.baseline.train import TrainConfig, train

    from .calibrate import calibrate_with_checkpoint

    raw = write_release(work / "release-uncalibrated", entries, name=name, version=version, build_config=config,
                        license=license, overwrite=True)
    cfg = TrainConfig.from_file(stage1 if isinstance(stage1, str) else None, stage1 if isinstance(stage1, dict) else None)
    run = work / "stage1"
    ckpt = train("stage1", str(raw), run, cfg, resume=True)  # a resumed build reuses its own stage-1 run
    # the calibrated release gets its own version (a minor bump of the uncalibrated parent's)
    return calibrate_with_checkpoint(str(raw), out, ckpt, version=None, overwrite=overwrite)


def recipe_names() -> List[str]:
    """The names of the shipped recipes (``builders/recipes/*.json``), sorted."""
    return sorted(p.stem for p in RECIPES_DIR.glob("*.json"))


def check_source(source: str) -> None:
    """Refuse a build source that is neither a shipped recipe, a recipe file nor a clip list on
    disk, with one line listing the shipped recipes (:class:`ConfigError`)."""
    if Path(source).exists() or (RECIPES_DIR / f"{source}.json").is_file():
        return
    raise ConfigError(f"{source}: no such recipe or clip list; the shipped recipes are {', '.join(recipe_names())} "
                      "(or give a recipe .json file, or a clip list .csv / .jsonl)")


def register(sub: Any) -> None:
    """``acciturn build`` (entry point ``acciturn.commands``)."""
    p = sub.add_parser("build", help="build a release from a clip list or a recipe (synthetic-mini, acciturn-cars-v1)")
    p.add_argument("source", help="recipe name or .json file, or a clip list (.csv / .jsonl)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="release folder to write (new or empty; a release written earlier is replaced with --overwrite)")
    p.add_argument("--workers", type=positive_int, default=1, metavar="N",
                   help="clips processed at the same time (processes, or Ray tasks with --executor ray; default 1)")
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local: a process pool of --workers on this machine (default); ray: one Ray task per clip "
                        "(a cluster when RAY_ADDRESS is set)")
    p.add_argument("--work", default=None, help="work folder (default <out>.work)")
    p.add_argument("--clips", default=None, help="clip list for recipes that need one")
    p.add_argument("--stage1-config", default=None, help="train stage 1 and calibrate (config name or file)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a release written earlier at --out (and start over a work folder of another configuration)")

    def run(args: argparse.Namespace) -> int:
        check_source(args.source)
        work = Path(args.work or Path(args.out).with_name(Path(args.out).name + ".work"))
        release = build(args.source, args.out, workers=args.workers, executor=args.executor, work=args.work,
                        clips_file=args.clips, stage1_config=args.stage1_config, overwrite=args.overwrite, native_log=True)
        report = work / "report" / "build_report.md"
        print(report.read_text())
        print(f"release: {release}\nreport: {report}\nnative log (pycolmap, child processes): {work / LOG_FILE}")
        return 0

    p.set_defaults(func=run)
