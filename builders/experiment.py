"""``acciturn experiment method [--size tiny|small|full]``: the method end to end, measured.

Steps (each with its own progress bar, and one bar over the steps):

1. **build** the ``synthetic-cars`` recipe (procedural cars, built without intrinsics) with a
   share of the training clips' SfM rotations corrupted (:mod:`builders.corrupt`), as an
   uncalibrated release;
2. **heldout**: write the ``synthetic-cars-heldout`` benchmark (:mod:`builders.heldout`);
3. **stage 1** on the train split (relative rotations of frame pairs);
4. **calibrate** every clip with the stage-1 model (``cali_err_deg`` per clip);
5. **stage 2** once per ``max_cali_err`` in ``(None, 30, 15, 7)`` on the calibrated train split;
6. **evaluate** stage 1 and every stage 2 on the validation split (clips of training
   instances kept out of training, with their render ground truth; one global rotation is
   estimated on half of the val clips and scored on the other half) and on the held-out
   benchmark (``acciturn eval`` protocol: one global rotation from its 100 calibration images).
   The ``max_cali_err`` reported as chosen is the best on **validation**; the held-out numbers
   are never used to choose anything.

Outputs in ``--out`` (default ``experiment-method-<size>``): ``report.json``, ``report.md``
and the plots ``error_cdf.png`` (held-out error CDFs), ``acc_vs_max_cali_err.png``,
``cali_err_hist.png`` (train clips' calibration error, corrupt vs clean) and ``azimuth.png``
(predicted vs true azimuth on the held-out images), beside the step outputs (``release/``,
``build/``, ``heldout/``, ``stage1/``, ``release-calibrated/``, ``stage2-*/``, ``eval/``).
A rerun with the same settings resumes after the last finished step; with other settings and
``--overwrite`` it redoes only the steps the change reaches (a new stage-2 setting keeps the
build, the held-out images and stage 1); any other non-empty folder is refused. What each step
reads and writes is one table, :data:`STEP_TABLE`; ``STEPS`` and the folder's entries derive from it.

``--size axes`` (and ``axes-tiny``, its smoke run) runs the same steps on another domain
(``"domain": "axes"`` in the settings): the build is the fixture's axis drawings
(:func:`acciturn_data.testing.make_release`, where stage 1 carries its frame over to new clips)
with the training clips corrupted by :func:`builders.corrupt.corrupt_release`, and the held-out
set a release of new clips, scored like the val split (one global rotation from half of its
clips, errors on the other half). It tests the calibration filter apart from the
representation problem of the cars.

Angles are degrees; rotations camera-from-object in OpenCV axes (docs/conventions.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from acciturn_data.atomic import read_json_dict, write_atomic
from acciturn_data.config import from_dict
from acciturn_data.partition import group_positions
from acciturn_data.outputs import OutputError, check_output
from acciturn_data.progress import bar as progress_bar

from .experiment_report import REPORT_FILES, auroc, threshold_tag, write_report  # noqa: F401 (auroc: importable from here too)

MARKER = "experiment.json"
THRESHOLDS: Tuple[Optional[float], ...] = (None, 30.0, 15.0, 7.0)
_TRAIN_COMMON = dict(backbone="resnet18", init="random", num_workers=0, checkpoint_every=0, seed=0, lr=1e-3,
                     weight_decay=5e-4)
# Sizes. ``small`` is sized for 2 CPU cores; ``full`` is the recipe's default data size at the
# same CPU-trainable resolution (benchmarks/gpu_paper_config.sh runs the paper's network).
SIZES: Dict[str, Dict[str, Any]] = {
    "tiny": {"recipe": dict(n_instances=4, frames=30, image_size=192, val_share=0.25, min_turn_deg=120.0,
                            max_turn_deg=150.0, motion_shares=[0.5, 0.5, 0.0], seed=0),
             "corrupt": {"share": 0.5, "seed": 0}, "heldout": dict(n_test=12, n_calibration=8, image_size=128),
             "stage1": dict(_TRAIN_COMMON, image_size=32, batch_size=8, epochs=1, steps_per_epoch=3,
                            pairs={"pairs_per_video": 16}),
             "stage2": dict(_TRAIN_COMMON, image_size=32, batch_size=8, epochs=1, steps_per_epoch=3, flip=True,
                            max_inplane_deg=10.0)},
    "small": {"recipe": dict(n_instances=36, frames=48, image_size=224, val_share=0.17, min_turn_deg=200.0,
                             max_turn_deg=300.0, motion_shares=[0.5, 0.5, 0.0], seed=0),
              "corrupt": {"share": 0.3, "seed": 0}, "heldout": dict(n_test=300, n_calibration=100, image_size=224),
              # the levers that measured as gains (docs/benchmarks.md, "Stage-1 levers"): the narrow
              # backbone, groups of 8 frames per clip (4 groups = 32 crops a step) and the turn-axis
              # prior; the cosine schedule, a gain on 96 clips, scored lower on this run's val clips
              "stage1": dict(_TRAIN_COMMON, backbone="resnet18-narrow", image_size=48, batch_size=4, frames_per_clip=8,
                             upright_weight=1.0, epochs=4, pairs={"pairs_per_video": 300}),
              "stage2": dict(_TRAIN_COMMON, backbone="resnet18-narrow", image_size=48, batch_size=32, epochs=8, flip=True,
                             max_inplane_deg=10.0)},
    "full": {"recipe": dict(n_instances=150, frames=60, image_size=256, val_share=0.1, seed=0),
             "corrupt": {"share": 0.3, "seed": 0}, "heldout": dict(n_test=300, n_calibration=100, image_size=256),
             "stage1": dict(_TRAIN_COMMON, image_size=96, batch_size=32, epochs=8, pairs={"pairs_per_video": 200}),
             "stage2": dict(_TRAIN_COMMON, image_size=96, batch_size=32, epochs=12, flip=True, max_inplane_deg=10.0)},
    # the paper's network and resolution, for a GPU machine (benchmarks/gpu_paper_config.sh)
    "paper": {"recipe": dict(n_instances=150, frames=60, image_size=256, val_share=0.1, seed=0),
              "corrupt": {"share": 0.3, "seed": 0}, "heldout": dict(n_test=300, n_calibration=100, image_size=256),
              "stage1": dict(_TRAIN_COMMON, backbone="resnet50", init="imagenet", image_size=224, batch_size=32, lr=1e-4,
                             epochs=10, num_workers=8, pairs={"pairs_per_video": 400}),
              "stage2": dict(_TRAIN_COMMON, backbone="resnet50", init="imagenet", image_size=224, batch_size=32, lr=1e-4,
                             epochs=20, num_workers=8, flip=True, max_inplane_deg=15.0)},
    # the calibration filter where stage 1 is known to carry its frame over to new clips: the
    # fixture's axis drawings (acciturn_data.testing.make_release) instead of rendered cars, the
    # same corruption of the training clips' SfM rotations, a held-out release of new clips
    "axes-tiny": {"domain": "axes",
                  "recipe": dict(videos=10, frames=8, image_size=32, seed=3, textured=False, val_every=5),
                  "corrupt": {"share": 0.4, "seed": 0},
                  "heldout": dict(videos=4, frames=8, image_size=32, seed=1003, textured=False),
                  "stage1": dict(_TRAIN_COMMON, image_size=32, batch_size=8, epochs=1, steps_per_epoch=3,
                                 pairs={"pairs_per_video": 8}),
                  "stage2": dict(_TRAIN_COMMON, image_size=32, batch_size=8, epochs=1, steps_per_epoch=3, flip=False,
                                 max_inplane_deg=0.0)},
    "axes": {"domain": "axes",
             "recipe": dict(videos=40, frames=24, image_size=64, seed=3, textured=False, val_every=5),
             "corrupt": {"share": 0.3, "seed": 0},
             "heldout": dict(videos=12, frames=24, image_size=64, seed=1003, textured=False),
             "stage1": dict(_TRAIN_COMMON, image_size=32, batch_size=32, epochs=5, pairs={"pairs_per_video": 96}),
             "stage2": dict(_TRAIN_COMMON, image_size=32, batch_size=32, epochs=8, flip=False, max_inplane_deg=0.0)},
}


@dataclass(frozen=True)
class Step:
    """One step of the experiment: the settings sections and earlier steps whose results it
    reads, and the entries it writes in the experiment folder (removed when it is redone)."""

    name: str
    sections: Tuple[str, ...] = ()
    inputs: Tuple[str, ...] = ()
    outputs: Tuple[str, ...] = ()


def _stage2_steps(thresholds: Sequence[Optional[float]]) -> Tuple[Step, ...]:
    return tuple(Step(f"stage2-{threshold_tag(t)}", ("stage2",), ("calibrate",), (f"stage2-{threshold_tag(t)}",))
                 for t in thresholds)


# the one table of steps, in the order they run; everything else about steps is derived from it
STEP_TABLE: Tuple[Step, ...] = (
    Step("build", ("domain", "recipe", "corrupt"), (), ("recipe.json", "release", "release.partial",
                                                        ".release.replaced-by-acciturn", "build")),
    Step("heldout", ("domain", "heldout"), (), ("heldout", "heldout.partial")),
    Step("stage1", ("stage1",), ("build",), ("stage1",)),
    Step("calibrate", (), ("stage1",), ("release-calibrated", "release-calibrated.partial",
                                        ".release-calibrated.replaced-by-acciturn")),
    *_stage2_steps(THRESHOLDS),
    Step("evaluate", (), ("heldout", *(s.name for s in _stage2_steps(THRESHOLDS))), ("eval",)),
    Step("report", (), ("evaluate",), REPORT_FILES),
)
STEPS: Tuple[str, ...] = tuple(s.name for s in STEP_TABLE)
_DEPENDS: Dict[str, Tuple[Tuple[str, ...], Tuple[str, ...]]] = {s.name: (s.sections, s.inputs) for s in STEP_TABLE}
_OUTPUTS: Dict[str, Tuple[str, ...]] = {s.name: s.outputs for s in STEP_TABLE}
# everything the experiment may leave in its folder
_ENTRIES = frozenset({MARKER, "experiment.log", *(name for s in STEP_TABLE for name in s.outputs)})


@dataclass(frozen=True)
class ExperimentSettings:
    """The sections of an experiment's settings (see :data:`SIZES`): the synthetic ``recipe``
    parameters, the ``corrupt`` spec, the ``heldout`` set, the ``stage1``/``stage2`` training
    settings, and the ``domain`` the clips come from."""

    recipe: Dict[str, Any]
    corrupt: Dict[str, Any]
    heldout: Dict[str, Any]
    stage1: Dict[str, Any]
    stage2: Dict[str, Any]
    domain: Literal["cars", "axes"] = "cars"


def settings_for(size: str, overrides: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """The settings of ``size`` (a copy), with top-level sections updated from ``overrides``;
    the sections are checked by :func:`acciturn_data.config.from_dict` (:class:`ExperimentSettings`)."""
    if size not in SIZES:
        raise ValueError(f"unknown size {size!r}; use one of {', '.join(SIZES)}")
    s = json.loads(json.dumps(SIZES[size]))
    for k, v in (overrides or {}).items():
        s[k] = dict(s[k], **v) if isinstance(v, dict) and isinstance(s.get(k), dict) else v
    from_dict(ExperimentSettings, s, f"experiment settings ({size}):")
    s["size"] = size
    s["thresholds"] = list(THRESHOLDS)
    return s


def _problem(out: Path) -> Optional[str]:
    marker = read_json_dict(out / MARKER)
    if marker is None or marker.get("experiment") != "method":
        return f"is not an experiment folder (no {MARKER} written by acciturn experiment)"
    foreign = sorted(p.name for p in out.iterdir() if p.name not in _ENTRIES)
    if foreign:
        return f"holds {foreign[0]}, which the experiment does not write"
    return None


def stale_steps(old: Dict[str, Any], new: Dict[str, Any]) -> List[str]:
    """Steps whose results a change of settings from ``old`` to ``new`` invalidates: those
    reading a changed section, and every step after them."""
    changed = {k for k in set(old) | set(new) if old.get(k) != new.get(k)}
    stale: List[str] = []
    for step in STEP_TABLE:  # in order, so a step's inputs are decided before it
        if changed & set(step.sections) or set(step.inputs) & set(stale) or ({"size", "thresholds"} & changed):
            stale.append(step.name)
    return stale


def _prepare(out: Path, settings: Dict[str, Any], overwrite: bool) -> Dict[str, Any]:
    check_output(out, "experiment", resume=True, owner=_problem)
    marker = read_json_dict(out / MARKER)
    if marker is not None and marker.get("settings") != settings:
        if not overwrite:
            raise OutputError(f"{out}: holds an experiment with other settings; pass --overwrite to redo the steps "
                              "they change (the others are kept), or give another --out")
        for step in stale_steps(marker.get("settings") or {}, settings):
            marker.get("done", {}).pop(step, None)
            for name in _OUTPUTS[step]:  # checked above: every entry is ours
                p = out / name
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                elif p.exists() or p.is_symlink():
                    p.unlink()
        marker["settings"] = settings
        write_atomic(out / MARKER, json.dumps(marker, indent=1))
    if marker is None:
        out.mkdir(parents=True, exist_ok=True)
        marker = {"experiment": "method", "settings": settings, "done": {}}
        write_atomic(out / MARKER, json.dumps(marker, indent=1))
    return marker


def _val_scores(fn: Callable[[List[Any]], np.ndarray], release: Path, seed: int = 0, split: str = "val",
                detail: bool = False) -> Optional[Dict[str, Any]]:
    """Score on ``split`` (default the val split): a global rotation (``R_gt ≈ R_pred @ ΔR``)
    from half of its clips (seeded), errors in degrees on the other half. ``detail`` adds
    what the held-out results carry: the 95% intervals, per-image errors and the aligned
    predicted and true azimuths (degrees)."""
    import acciturn_data
    from acciturn_data import so3
    from acciturn_data.eval.metrics import global_alignment, rotation_errors_deg, summarize

    ds = acciturn_data.load(split=split, source=str(release))
    if len(ds) == 0:
        return None
    vids = sorted(set(ds.video_ids))
    if len(vids) < 2:
        return None
    pick = set(np.random.default_rng(seed).choice(len(vids), size=len(vids) // 2, replace=False).tolist())
    fit_clips = {v for k, v in enumerate(vids) if k in pick}
    samples = [ds[i] for i in range(len(ds))]
    R_pred = np.concatenate([fn([s["image"] for s in samples[a:a + 64]]) for a in range(0, len(samples), 64)])
    R_gt = np.stack([s["R_gt"] for s in samples])
    fit = np.array([v in fit_clips for v in ds.video_ids])
    delta, fit_err = global_alignment(R_pred[fit], R_gt[fit])
    errors = rotation_errors_deg(R_pred[~fit] @ delta, R_gt[~fit])
    m = summarize(errors, bootstrap=1000 if detail else 200, seed=seed)
    out = {"n": int((~fit).sum()), "n_fit": int(fit.sum()), "fit_error_deg": fit_err, "acc_at_30": m["acc_at_30"],
           "median_deg": m["median_deg"]}
    if detail:
        out.update(ci95=m.get("ci95"), errors=errors.tolist(),
                   azimuth_pred=so3.matrix_to_euler(R_pred[~fit] @ delta, degrees=True)[0].tolist(),
                   azimuth_true=so3.matrix_to_euler(R_gt[~fit], degrees=True)[0].tolist())
    return out


def _axes_release(out: Path, spec: Dict[str, Any], splits: List[str], name: str) -> Path:
    """An uncalibrated release of the fixture's axis drawings (:func:`acciturn_data.testing.make_release`)."""
    from acciturn_data.testing import make_release

    return make_release(out, videos=spec["videos"], frames=spec["frames"], seed=spec["seed"],
                        image_size=spec["image_size"], textured=spec["textured"], splits=splits, calibrated=False,
                        name=name, version="0.1.0")


def _heldout(fn: Callable[[List[Any]], np.ndarray], data: Path, out: Path, n_cal: int) -> Dict[str, Any]:
    """Score on the held-out benchmark like ``acciturn eval`` and return metrics, per-image errors
    and the aligned predicted and true azimuths."""
    from acciturn_data import so3
    from acciturn_data.eval import evaluate_model, get_benchmark, read_rotations
    from acciturn_data.eval.metrics import rotation_errors_deg

    rep = evaluate_model(fn, "synthetic-cars-heldout", str(data), calibrate_on=f"train:{n_cal}", out=out, overwrite=True,
                         bootstrap=1000)
    items = get_benchmark("synthetic-cars-heldout").items(str(data))
    preds = read_rotations(out / "predictions.jsonl")
    R = preds.lookup([it.image_id for it in items]) @ np.asarray(rep["calibration"]["delta_R"])
    R_gt = np.stack([it.R_gt for it in items])
    errors = rotation_errors_deg(R, R_gt)
    m = rep["metrics"]
    return {"n": m["n"], "acc_at_30": m["acc_at_30"], "median_deg": m["median_deg"], "ci95": m.get("ci95"),
            "fit_error_deg": rep["calibration"]["fit_error_deg"], "errors": errors.tolist(),
            "azimuth_pred": so3.matrix_to_euler(R, degrees=True)[0].tolist(),
            "azimuth_true": [it.azimuth_deg for it in items]}


def _clip_table(calibrated: Path, corruption: Optional[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """One row per ok clip: split, calibration error, corruption kind (None when clean) and the
    SfM rotations' own error against the render ground truth (``calibrate(R_sfm, R_gt)``)."""
    import acciturn_data
    from acciturn_data import so3

    plan = (corruption or {}).get("clips", {})
    ds = acciturn_data.load(split=None, source=str(calibrated))
    R_sfm = ds.R_sfm()
    rows = {}
    for v in acciturn_data.open_release(str(calibrated)).videos.to_pylist():
        if v["status"] == "ok":
            rows[v["video_id"]] = {"video_id": v["video_id"], "split": v["split"], "cali_err_deg": v["cali_err_deg"],
                                   "corruption": plan.get(v["video_id"], {}).get("kind")}
    groups = group_positions(ds.video_ids)
    for vid in rows:
        idx = groups[vid]
        R_gt = np.stack([ds[i]["R_gt"] for i in idx])
        rows[vid]["sfm_err_vs_gt_deg"] = float(so3.calibrate(R_sfm[idx], R_gt)[1])
        rows[vid]["frames"] = len(idx)
    return list(rows.values())


def run_experiment(size: str = "small", out: "str | Path" = None, *, workers: int = 2, threads: int = 1,
                   overwrite: bool = False, overrides: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """Run (or resume) the experiment into ``out`` and return the report dict (also written as
    ``report.json``/``report.md`` with the plots)."""
    settings = settings_for(size, overrides)
    out = Path(out or f"experiment-method-{size}")
    marker = _prepare(out, settings, overwrite)
    from .terminal import native_output_to

    tqdm.write(f"experiment: native log output goes to {out / 'experiment.log'}")
    with native_output_to(out / "experiment.log", append=True):
        return _steps(out, settings, marker, workers, threads)


def _steps(out: Path, settings: Dict[str, Any], marker: Dict[str, Any], workers: int, threads: int) -> Dict[str, Any]:
    done: Dict[str, Any] = marker["done"]

    def finish(step: str, info: Dict[str, Any]) -> None:
        done[step] = info
        write_atomic(out / MARKER, json.dumps(marker, indent=1))

    bar = progress_bar(total=len(STEPS), desc="experiment", unit="step", position=0)

    def advance() -> None:
        bar.n = sum(1 for s in STEPS if s in done)
        bar.refresh()

    advance()

    def step(name: str) -> bool:
        bar.set_postfix_str(name)
        if name in done:
            return False
        tqdm.write(f"experiment: {name}")
        return True

    t0 = time.perf_counter()
    release, calibrated, heldout = out / "release", out / "release-calibrated", out / "heldout"
    axes = settings.get("domain", "cars") == "axes"
    if axes and step("build"):
        from .corrupt import corrupt_release

        r = settings["recipe"]
        write_atomic(out / "recipe.json", json.dumps({"domain": "axes", **r, "corrupt": settings["corrupt"]}, indent=1))
        t = time.perf_counter()
        shutil.rmtree(out / "build", ignore_errors=True)
        splits = ["val" if k % r["val_every"] == r["val_every"] - 1 else "train" for k in range(r["videos"])]
        source = _axes_release(out / "build" / "release-clean", r, splits, "acciturn-axes-method")
        corrupt_release(str(source), release, settings["corrupt"], overwrite=True)
        finish("build", {"s": time.perf_counter() - t})
    elif step("build"):
        from .build import build
        from .synthetic_cars import recipe

        r = recipe(**settings["recipe"], name="synthetic-cars-method")
        r.update({"intrinsics": "withheld", "corrupt": settings["corrupt"]})
        write_atomic(out / "recipe.json", json.dumps(r, indent=1))
        t = time.perf_counter()
        build(str(out / "recipe.json"), release, workers=workers, work=out / "build", overwrite=True)
        finish("build", {"s": time.perf_counter() - t})
    advance()
    if step("heldout"):
        from .heldout import write_heldout

        h = settings["heldout"]
        t = time.perf_counter()
        if axes:
            shutil.rmtree(heldout, ignore_errors=True)
            _axes_release(heldout, h, ["test"] * h["videos"], "acciturn-axes-heldout")
        else:
            write_heldout(heldout, h["n_test"], h["n_calibration"], image_size=h["image_size"], overwrite=True)
        finish("heldout", {"s": time.perf_counter() - t})
    advance()

    import torch

    from acciturn_data.baseline.train import TrainConfig, train

    torch.set_num_threads(threads)  # on a shared 2-core machine 2 threads ran 4x slower than 1

    if step("stage1"):
        shutil.rmtree(out / "stage1", ignore_errors=True)  # an unfinished run of ours: start it over
        t = time.perf_counter()
        ck = train("stage1", str(release), out / "stage1", TrainConfig(**settings["stage1"]))
        finish("stage1", {"s": time.perf_counter() - t, "checkpoint": str(Path(ck).relative_to(out))})
    advance()
    ck1 = out / done["stage1"]["checkpoint"]
    if step("calibrate"):
        from .calibrate import calibrate_with_checkpoint

        t = time.perf_counter()
        calibrate_with_checkpoint(str(release), calibrated, ck1, overwrite=True)
        finish("calibrate", {"s": time.perf_counter() - t})
    advance()
    import acciturn_data

    videos = acciturn_data.open_release(str(calibrated)).videos.to_pylist()
    for thr in THRESHOLDS:
        name = f"stage2-{threshold_tag(thr)}"
        if step(name):
            kept = [v for v in videos if v["split"] == "train" and v["status"] == "ok"
                    and (thr is None or (v["cali_err_deg"] is not None and v["cali_err_deg"] <= thr))]
            info: Dict[str, Any] = {"train_clips": len(kept)}
            if kept:
                shutil.rmtree(out / name, ignore_errors=True)
                t = time.perf_counter()
                ck = train("stage2", str(calibrated), out / name, TrainConfig(**settings["stage2"], max_cali_err=thr))
                info.update(s=time.perf_counter() - t, checkpoint=str(Path(ck).relative_to(out)))
            finish(name, info)
        advance()
    if step("evaluate"):
        from acciturn_data.baseline.predict import predictor

        results: Dict[str, Any] = {}
        models = [("stage1", ck1)] + [(f"stage2-{threshold_tag(t)}", out / done[f"stage2-{threshold_tag(t)}"]["checkpoint"])
                                      for t in THRESHOLDS if done[f"stage2-{threshold_tag(t)}"].get("checkpoint")]
        for name, ck in progress_bar(models, desc="evaluating", unit="model"):
            fn, _ = predictor(ck)
            scored = (_val_scores(fn, heldout, split="test", detail=True) if axes else
                      _heldout(fn, heldout, out / "eval" / name, settings["heldout"]["n_calibration"]))
            results[name] = {"val": _val_scores(fn, calibrated), "heldout": scored}
        (out / "eval").mkdir(exist_ok=True)
        write_atomic(out / "eval" / "results.json", json.dumps(results))
        finish("evaluate", {})
    advance()
    results = json.loads((out / "eval" / "results.json").read_text())
    corruption = acciturn_data.open_release(str(calibrated)).manifest["build"]["config"].get("corruption")
    clips = _clip_table(calibrated, corruption)
    report = write_report(out, settings, done, results, clips, corruption, videos)
    finish("report", {"s_total_this_run": time.perf_counter() - t0})
    advance()
    bar.close()
    return report


def register(sub: Any) -> None:
    """``acciturn experiment method`` (entry point ``acciturn.commands``)."""
    p = sub.add_parser("experiment", help="run a measured experiment end to end (method: build → stage 1 → "
                                          "calibration → stage 2 at several max_cali_err → held-out evaluation)")
    p.add_argument("name", choices=["method"], help="the experiment to run")
    p.add_argument("--size", choices=list(SIZES), default="small",
                   help="tiny (a smoke run), small (sized for 2 CPU cores), full (150 instances, CPU resolution), "
                        "paper (ResNet-50 at 224 px, for a GPU), or axes / axes-tiny (the calibration filter on the "
                        "fixture's axis drawings, where stage 1 carries its frame over to new clips)")
    p.add_argument("--settings", default=None, metavar="FILE",
                   help="JSON object of settings overrides by section, e.g. {\"stage1\": {\"epochs\": 2}}")
    p.add_argument("--out", default=None, help="experiment folder (default experiment-method-<size>); reruns resume")
    p.add_argument("--workers", type=int, default=2, help="build processes (default 2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for training and prediction (default 1)")
    p.add_argument("--overwrite", action="store_true", help="rerun an earlier experiment folder with other settings (redoes only the steps they change)")

    def run(args: argparse.Namespace) -> int:
        if args.workers < 1 or args.threads < 1:
            raise SystemExit("acciturn experiment: error: --workers and --threads must be at least 1")
        try:
            overrides = None
            if args.settings:
                try:
                    overrides = json.loads(Path(args.settings).read_text(encoding="utf-8"))
                except (OSError, ValueError) as exc:
                    raise ValueError(f"{args.settings}: not a readable JSON settings file ({exc})") from None
                if not isinstance(overrides, dict):
                    raise ValueError(f"{args.settings}: settings must be a JSON object of sections")
            report = run_experiment(args.size, args.out, workers=args.workers, threads=args.threads,
                                    overwrite=args.overwrite, overrides=overrides)
        except (OutputError, ValueError) as exc:
            raise SystemExit(f"acciturn experiment: error: {exc}") from None
        print(Path(report["paths"]["markdown"]).read_text())
        return 0

    p.set_defaults(func=run)


def main(argv: Optional[List[str]] = None) -> int:
    """``python -m builders.experiment method ...``: the ``acciturn experiment`` command for a
    checkout that is on ``PYTHONPATH`` but not installed (no entry points), e.g. a GPU machine."""
    parser = argparse.ArgumentParser(prog="python -m builders.experiment")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    sub.choices["experiment"].prog = "python -m builders.experiment"
    args = parser.parse_args(["experiment", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
