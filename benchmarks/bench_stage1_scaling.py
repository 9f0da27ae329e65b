"""Does stage 1 learn a frame shared across instances when it sees more of them? Measured at
fixed compute.

Stage 1 (``acciturn_data.baseline``) learns ``R̂ = f(image)`` from frame pairs of each clip with
the relative loss ``dist(R_i R_jᵀ, R̂_i R̂_jᵀ)``, so each clip's unknown SfM frame cancels and a
canonical frame shared by the instances has to *emerge*. This study trains stage 1 on ``N``
procedural car clips for several ``N`` with the **same number of optimiser steps**, and scores
every model on the ``synthetic-cars-heldout`` benchmark exactly like ``acciturn experiment
method`` does (one global rotation from the benchmark's 100 calibration images).

Data, bypassing SfM (SfM's own accuracy on clean clips, about 2° from the truth, is measured
in ``bench_sfm.py`` / docs/benchmarks.md): the ``synthetic-cars`` recipe's clips
(:func:`builders.synthetic_cars.clip_specs`, instance seeds from the training range, donut and
roundabout motions, elevation 0-35°, turns of 200-300°, random start azimuth, photo
backgrounds, blur/noise/JPEG) rendered by :func:`builders.synthetic.render_clip` at
``--render-size`` pixels. Each frame's training crop is the **tight box of the object mask**
(not squared, no margin): the held-out benchmark's own input crop, which the trainer and the
evaluation both letterbox to ``--image-size``. A clip's rotations are written as
``R_sfm_i = R_gt_i @ S_clip`` with ``S_clip`` a seeded uniform random rotation per clip (the
arbitrary SfM frame, on the right), and ``R_gt`` is recorded. The clips of a smaller ``N`` are
the first ``N`` of the largest (nested subsets).

Measured per ``N``: wall seconds of stage 1; held-out Acc@30° and median error; the training
clips' calibration error ``so3.calibrate(R_sfm, R_pred)`` (how well the model fits each clip's
own rotations); and the training images' error after **one** global rotation fitted on all of
them (``R_gt ≈ R_pred @ Δ``: whether the frame is shared even in-sample).

Cross-fit (``--crossfit-steps`` > 0, at the largest ``N``): ``--corrupt-share`` of the clips get
their ``R_sfm`` corrupted by :func:`builders.corrupt.corrupt_rotations` (flip / scale / noise,
recorded), the clips are split into two seeded folds, one stage-1 model is trained per fold,
and every clip is calibrated by both: in-sample (the model that trained on it) and cross-fit
(the model that did not). Reported: AUROC of calibration error for corrupt vs clean clips for
each.

Conventions: rotations are camera-from-object ``(…, 3, 3)`` in OpenCV camera axes, object frame
of docs/conventions.md; angles in degrees; Acc@30° is the share of errors below 30°.

    python benchmarks/bench_stage1_scaling.py --out bench-stage1-scaling

Outputs in ``--out``: ``results.json``, ``scaling.png`` and the printed Markdown table, beside
``clips/`` (rendered clips), ``release-N<n>/``, ``run-N<n>/``, ``heldout/``, ``eval-N<n>/``, the
longer run's ``run-N<n>-s<steps>/`` and ``eval-N<n>-s<steps>/`` (``--long-steps``), and
the cross-fit's ``release-crossfit-fold<k>/``, ``run-crossfit-fold<k>/``. A rerun reuses
renders, releases and finished training runs.
"""

from __future__ import annotations

import argparse
import io
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
from PIL import Image
from tqdm import tqdm

from acciturn_data import so3
from acciturn_data.atomic import write_atomic
from acciturn_data.writer import FrameSample, VideoEntry, write_release
from builders.corrupt import corrupt_entries
from builders.crops import drop_reason
from builders.experiment import auroc
from builders.synthetic import SyntheticClipSpec, render_clip
from builders.synthetic_cars import clip_specs

CATEGORY = "car"
# --augment: stage-1 augmentation (mirrored pairs, colour jitter, background replaced outside the mask)
AUGMENT = {True: dict(pair_flip=True, color_jitter=0.3, background="random")}


# ----------------------------------------------------------------------------------------- data
def render_clips(specs: Sequence[SyntheticClipSpec], clips_dir: Path) -> List[Path]:
    """Render every spec into ``clips_dir/<clip_id>`` (skipped when its ``meta.json`` exists)."""
    out = []
    for spec in tqdm(specs, desc="rendering clips", unit="clip", disable=None):
        d = clips_dir / spec.clip_id
        if not (d / "meta.json").is_file():
            render_clip(spec, d)
        out.append(d)
    return out


def tight_crop(frame: Image.Image, mask: np.ndarray) -> "tuple[Image.Image, bytes, list]":
    """The tight box of ``mask`` (integer pixel edges, origin top-left): the crop, its mask as
    PNG bytes and the box ``[x0, y0, x1, y1]`` in frame pixels (the benchmark's crop)."""
    ys, xs = np.nonzero(mask)
    box = [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]
    buf = io.BytesIO()
    Image.fromarray(mask.astype(np.uint8) * 255).crop(box).save(buf, format="PNG")
    return frame.crop(box), buf.getvalue(), box


def clip_entry(clip_dir: Path, index: int, seed: int) -> VideoEntry:
    """One rendered clip as a release entry: tight crops, ``R_gt`` from the render and
    ``R_sfm = R_gt @ S`` with ``S`` a uniform rotation drawn from ``(seed, index)``."""
    meta = json.loads((clip_dir / "meta.json").read_text())
    S = so3.random_rotations(1, np.random.default_rng([int(seed), 41, int(index)]))[0]
    frames = []
    for i, name in enumerate(meta["frames"]):
        mask = np.asarray(Image.open(clip_dir / "masks" / name.replace(".jpg", ".png"))) > 127
        if drop_reason(mask) is not None:
            continue
        with Image.open(clip_dir / "frames" / name) as im:
            crop, mask_png, box = tight_crop(im.convert("RGB"), mask)
        buf = io.BytesIO()
        crop.save(buf, format="JPEG", quality=95)
        R_gt = np.asarray(meta["R_gt"][i])
        frames.append(FrameSample(frame_index=i, jpeg=buf.getvalue(), R_sfm=so3.project_to_so3(R_gt @ S),
                                  mask_png=mask_png, R_gt=R_gt, bbox_xyxy=box))
    spec = meta["spec"]
    return VideoEntry(video_id=spec["clip_id"], split="train", category=CATEGORY, frames=frames,
                      num_source_frames=len(meta["frames"]), sfm_registered=len(frames))


def write_entries(out: Path, entries: List[VideoEntry], name: str, config: Dict[str, Any]) -> Path:
    """Write ``entries`` as a release (skipped when one with the same config is already there)."""
    manifest = out / "manifest.json"
    if manifest.is_file() and json.loads(manifest.read_text())["build"]["config"] == json.loads(json.dumps(config)):
        return out
    return write_release(out, entries, name=name, version="0.1.0", build_config=config, license="CC0-1.0",
                         overwrite=True)


# ------------------------------------------------------------------------------------ training
def train_stage1(release: Path, run: Path, args: argparse.Namespace, steps: int) -> Dict[str, Any]:
    """Stage 1 on the release's ``train`` split for exactly ``steps`` optimiser steps of
    ``args.batch`` pairs (``args.epochs`` epochs of ``steps // epochs``; every epoch draws
    enough pairs per clip that no pair repeats within it). Returns checkpoint and seconds."""
    import acciturn_data
    from acciturn_data.baseline.train import TrainConfig, train

    n_clips = len(set(acciturn_data.load(split="train", source=str(release)).video_ids))
    per_epoch = steps // args.epochs
    settings = dict(backbone="resnet18", init="random", image_size=args.image_size, batch_size=args.batch,
                    lr=args.lr, weight_decay=5e-4, epochs=args.epochs, steps_per_epoch=per_epoch, seed=args.seed,
                    num_workers=0, checkpoint_every=0, pairs={"pairs_per_video": -(-per_epoch * args.batch // n_clips)})
    cfg = TrainConfig.checked({**settings, **AUGMENT.get(args.augment, {}), **args.stage1}, where="--stage1")
    done = run / "model.pt"
    timing = run / "wall_s.json"
    if done.is_file() and timing.is_file():
        return {"checkpoint": done, "s": json.loads(timing.read_text())["s"], "steps": per_epoch * args.epochs}
    t = time.perf_counter()
    ck = train("stage1", str(release), run, cfg, resume=True)
    s = time.perf_counter() - t
    write_atomic(timing, json.dumps({"s": s}))
    return {"checkpoint": ck, "s": s, "steps": per_epoch * args.epochs}


def model_fn(checkpoint: Path) -> Callable[[List[Image.Image]], np.ndarray]:
    """PIL crops → stage-1 rotations ``(B, 3, 3)`` (the network's own frame)."""
    from acciturn_data.baseline.predict import predictor

    return predictor(checkpoint, require_stage="stage1")[0]


# ----------------------------------------------------------------------------------- measuring
def predict_release_split(fn: Callable, release: Path, split: Optional[str]) -> Dict[str, Any]:
    """Predictions, ``R_sfm``, ``R_gt`` and clip ids of every sample of ``split``."""
    import acciturn_data

    ds = acciturn_data.load(split=split, source=str(release))
    samples = [ds[i] for i in range(len(ds))]
    R_pred = np.concatenate([fn([s["image"] for s in samples[a:a + 128]]) for a in range(0, len(samples), 128)])
    return {"R_pred": R_pred, "R_sfm": np.stack([s["R_sfm"] for s in samples]),
            "R_gt": np.stack([s["R_gt"] for s in samples]), "video_ids": np.asarray(ds.video_ids)}


def clip_calibration_errors(p: Dict[str, Any], clips: Optional[Sequence[str]] = None) -> Dict[str, float]:
    """Per clip: ``so3.calibrate(R_sfm, R_pred)``'s error in degrees (the clip's ``cali_err_deg``)."""
    out = {}
    for vid in (clips if clips is not None else sorted(set(p["video_ids"].tolist()))):
        sel = p["video_ids"] == vid
        out[str(vid)] = float(so3.calibrate(p["R_sfm"][sel], p["R_pred"][sel])[1])
    return out


def shared_frame_scores(p: Dict[str, Any]) -> Dict[str, float]:
    """One global rotation ``Δ`` (``R_gt ≈ R_pred @ Δ``) fitted on all the given images, and the
    Acc@30° / median of the aligned errors: whether one frame serves every clip."""
    from acciturn_data.eval.metrics import accuracy, global_alignment, rotation_errors_deg

    rng = np.random.default_rng(0)
    pick = rng.choice(len(p["R_pred"]), size=min(2000, len(p["R_pred"])), replace=False)  # candidate search is O(n²)
    delta, _ = global_alignment(p["R_pred"][pick], p["R_gt"][pick])
    err = rotation_errors_deg(p["R_pred"] @ delta, p["R_gt"])
    return {"acc_at_30": accuracy(err), "median_deg": float(np.median(err))}


def heldout_scores(fn: Callable, heldout: Path, out: Path, n_cal: int) -> Dict[str, Any]:
    """``acciturn eval`` protocol on ``synthetic-cars-heldout``: one global rotation from
    ``n_cal`` calibration images, then Acc@30° and median error on the test images."""
    from acciturn_data.eval import evaluate_model

    from acciturn_data.eval import get_benchmark, read_rotations
    from acciturn_data.eval.metrics import accuracy

    rep = evaluate_model(fn, "synthetic-cars-heldout", str(heldout), calibrate_on=f"train:{n_cal}", out=out,
                         overwrite=True, bootstrap=1000)
    m = rep["metrics"]
    items = get_benchmark("synthetic-cars-heldout").items(str(heldout))
    R_raw = read_rotations(out / "predictions.jsonl").lookup([it.image_id for it in items])
    R = R_raw @ np.asarray(rep["calibration"]["delta_R"])
    R_gt = np.stack([it.R_gt for it in items])
    folded = np.minimum(so3.geodesic_deg(R, R_gt), so3.geodesic_deg(R, R_gt @ so3.rot_z(np.pi)))
    return {"n": m["n"], "acc_at_30": m["acc_at_30"], "median_deg": m["median_deg"], "ci95": m.get("ci95"),
            "calibration_fit_error_deg": rep["calibration"]["fit_error_deg"],
            # diagnostics: front/rear folded (the error to the nearer of R_gt and R_gt Rz(180°), the
            # vehicle frame's front/rear half-turn), and the predictions' spread about their mean (a
            # collapse to one output shows as a spread near 0)
            "front_rear_folded_acc_at_30": accuracy(folded),
            "prediction_spread_deg": float(np.median(so3.geodesic_deg(R_raw, so3.project_to_so3(R_raw.mean(0))[None])))}


def constant_baseline(heldout: Path) -> float:
    """Acc@30° of the best single constant rotation on the test images (chosen among the test
    rotations themselves, an optimistic reference for a model that collapses to one pose)."""
    from acciturn_data.eval import get_benchmark
    from acciturn_data.eval.metrics import accuracy

    R = np.stack([it.R_gt for it in get_benchmark("synthetic-cars-heldout").items(str(heldout))])
    return max(accuracy(so3.geodesic_deg(R, R[k][None])) for k in range(len(R)))


def quantiles(values: Sequence[float]) -> Dict[str, float]:
    v = np.asarray(list(values), dtype=np.float64)
    return {"min": float(v.min()), "q25": float(np.quantile(v, 0.25)), "median": float(np.median(v)),
            "q75": float(np.quantile(v, 0.75)), "max": float(v.max())}


# ------------------------------------------------------------------------------------- studies
def scaling_run(n: int, entries: List[VideoEntry], args: argparse.Namespace, heldout: Path,
                steps: Optional[int] = None) -> Dict[str, Any]:
    """Train on the first ``n`` clips for ``steps`` (default ``args.steps``, the fixed budget) and
    measure (see the module docstring)."""
    out = Path(args.out)
    steps = steps or args.steps
    tag = (f"N{n}" if steps == 1000 else f"N{n}-s{steps}") + run_suffix(args)  # 1000: the default budget
    release = write_entries(out / f"release-N{n}", entries[:n], f"stage1-scaling-n{n}",
                            {"study": "stage1-scaling", "n_clips": n, **_data_settings(args)})
    tr = train_stage1(release, out / f"run-{tag}", args, steps)
    fn = model_fn(tr["checkpoint"])
    p = predict_release_split(fn, release, "train")
    cali = clip_calibration_errors(p)
    return {"n_clips": n, "n_frames": int(len(p["R_pred"])), "steps": tr["steps"], "batch_pairs": args.batch,
            "wall_s": tr["s"], "heldout": heldout_scores(fn, heldout, out / f"eval-{tag}", args.heldout_cal),
            "train_cali_err_deg": quantiles(cali.values()), "train_cali_err_per_clip": cali,
            "train_images_one_global_rotation": shared_frame_scores(p)}


def crossfit_run(entries: List[VideoEntry], args: argparse.Namespace, heldout: Path) -> Dict[str, Any]:
    """Corrupt a share of the clips, train one model per fold, calibrate every clip in-sample and
    cross-fit, and report the AUROC of calibration error (corrupt vs clean) for each."""
    out = Path(args.out)
    corrupted, record = corrupt_entries(entries, {"share": args.corrupt_share, "seed": args.seed})
    ids = [e.video_id for e in corrupted]
    fold_of = {v: int(k) for v, k in zip(ids, np.random.default_rng([args.seed, 51]).permutation(len(ids)) % 2)}
    in_sample: Dict[str, float] = {}
    cross: Dict[str, float] = {}
    folds = []
    for k in (0, 1):
        fold_entries = [replace(e, split="train" if fold_of[e.video_id] == k else "val") for e in corrupted]
        release = write_entries(out / f"release-crossfit-fold{k}", fold_entries, f"stage1-crossfit-fold{k}",
                                {"study": "stage1-crossfit", "fold": k, "corruption": record, **_data_settings(args)})
        tr = train_stage1(release, out / f"run-crossfit-fold{k}", args, args.crossfit_steps)
        fn = model_fn(tr["checkpoint"])
        p = predict_release_split(fn, release, None)
        errs = clip_calibration_errors(p)
        for vid, e in errs.items():
            (in_sample if fold_of[vid] == k else cross)[vid] = e
        folds.append({"fold": k, "train_clips": sum(1 for v in ids if fold_of[v] == k), "steps": tr["steps"],
                      "wall_s": tr["s"], "heldout": heldout_scores(fn, heldout, out / f"eval-crossfit-fold{k}",
                                                                   args.heldout_cal)})
    corrupt = [v in record["clips"] for v in ids]
    kinds = {v: record["clips"][v]["kind"] for v in ids if v in record["clips"]}
    summary = {}
    for name, errs in (("in_sample", in_sample), ("cross_fit", cross)):
        scores = [errs[v] for v in ids]
        clean = [e for e, c in zip(scores, corrupt) if not c]
        summary[name] = {"auroc": auroc(scores, corrupt), "clean_cali_err_deg": quantiles(clean),
                         "corrupt_cali_err_deg": {kind: quantiles([errs[v] for v in kinds if kinds[v] == kind])
                                                  for kind in sorted(set(kinds.values()))}}
    return {"n_clips": len(ids), "n_corrupt": len(kinds), "kinds": {k: list(kinds.values()).count(k) for k in set(kinds.values())},
            "folds": folds, **summary, "per_clip": [{"video_id": v, "fold": fold_of[v], "corruption": kinds.get(v),
                                                     "in_sample_deg": in_sample[v], "cross_fit_deg": cross[v]} for v in ids]}


def run_suffix(args: argparse.Namespace) -> str:
    """What sets a run's training apart from the default one, for its folder and results names:
    ``-aug``, ``-lr<lr>``, ``-img<side>`` for an input side other than 48, ``-<key><value>`` per
    ``--stage1`` setting (e.g. ``-upright_weight1``)."""
    return (("-aug" if args.augment else "") + ("" if args.lr == 1e-3 else f"-lr{args.lr:g}")
            + ("" if args.image_size == 48 else f"-img{args.image_size}")
            + "".join(f"-{k}{v:g}" if isinstance(v, (int, float)) else f"-{k}{v}" for k, v in sorted(args.stage1.items())))


def _data_settings(args: argparse.Namespace) -> Dict[str, Any]:
    return {"frames": args.frames, "render_size": args.render_size, "seed": args.seed, "crop": "tight mask box",
            "min_turn_deg": 200.0, "max_turn_deg": 300.0, "motions": "donut, roundabout (50/50)"}


# ----------------------------------------------------------------------------------- reporting
def plot(results: Dict[str, Any], path: Path) -> None:
    """Held-out Acc@30° and median, and the train clips' calibration error, against ``N``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["scaling"]
    n = [r["n_clips"] for r in rows]
    fig, ax = plt.subplots(1, 3 if results.get("crossfit") else 2, figsize=(14 if results.get("crossfit") else 10, 4))
    ax[0].plot(n, [100 * r["heldout"]["acc_at_30"] for r in rows], "o-", label="held-out Acc@30°")
    ax[0].plot(n, [100 * r["train_images_one_global_rotation"]["acc_at_30"] for r in rows], "s--",
               label="train images, one global rotation")
    ax[0].axhline(100 * results["constant_baseline_acc_at_30"], color="grey", lw=0.8, ls=":",
                  label="best constant rotation (chosen on the test set)")
    if results.get("long"):
        lr = results["long"]
        ax[0].plot([lr["n_clips"]], [100 * lr["heldout"]["acc_at_30"]], "*", ms=12, color="tab:green",
                   label=f"held-out, {lr['steps']} steps")
    ax[0].set(xscale="log", xlabel="training clips N", ylabel="%", title=f"Acc@30° at {rows[0]['steps']} steps")
    ax[0].set_xticks(n, [str(v) for v in n])
    ax[0].minorticks_off()
    ax[0].legend(fontsize=8)
    ax[1].boxplot([list(r["train_cali_err_per_clip"].values()) for r in rows], tick_labels=[str(v) for v in n])
    ax[1].plot(range(1, len(n) + 1), [r["heldout"]["median_deg"] for r in rows], "o-", label="held-out median error")
    ax[1].set(xlabel="training clips N", ylabel="degrees", title="train clips' calibration error (box) / held-out median")
    ax[1].legend(fontsize=8)
    cf = results.get("crossfit")
    if cf:
        clips = cf["per_clip"]
        for j, key in enumerate(("in_sample_deg", "cross_fit_deg")):
            for bad, colour in ((False, "tab:blue"), (True, "tab:red")):
                v = [c[key] for c in clips if (c["corruption"] is not None) == bad]
                ax[2].scatter(np.full(len(v), j) + (0.12 if bad else -0.12) + np.random.default_rng(j).uniform(-0.05, 0.05, len(v)),
                              v, s=6, color=colour, label=("corrupt" if bad else "clean") if j == 0 else None)
        ax[2].set_xticks([0, 1], [f"in-sample\nAUROC {cf['in_sample']['auroc']:.2f}",
                                  f"cross-fit\nAUROC {cf['cross_fit']['auroc']:.2f}"])
        ax[2].set(ylabel="calibration error (°)", title=f"{cf['n_clips']} clips, {cf['n_corrupt']} corrupt")
        ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(results: Dict[str, Any]) -> str:
    """The Markdown tables of the results."""
    lines = [f"Best constant rotation on the held-out test images: Acc@30° "
             f"{100 * results['constant_baseline_acc_at_30']:.1f}%.", "", "| N clips | frames | steps × pairs | wall s | held-out Acc@30° | held-out median | train-clip cali err median (q25-q75) | train images, one global rotation: Acc@30° / median |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results["scaling"] + ([results["long"]] if results.get("long") else []):
        h, c, g = r["heldout"], r["train_cali_err_deg"], r["train_images_one_global_rotation"]
        lines.append(f"| {r['n_clips']} | {r['n_frames']} | {r['steps']} × {r['batch_pairs']} | {r['wall_s']:.0f} | "
                     f"{100 * h['acc_at_30']:.1f}% | {h['median_deg']:.1f}° | {c['median']:.1f}° ({c['q25']:.1f}-{c['q75']:.1f}) | "
                     f"{100 * g['acc_at_30']:.1f}% / {g['median_deg']:.1f}° |")
    cf = results.get("crossfit")
    if cf:
        lines += ["", f"Cross-fit: {cf['n_clips']} clips, {cf['n_corrupt']} corrupt {cf['kinds']}, 2 folds of "
                      f"{cf['folds'][0]['steps']} steps each.", "",
                  "| calibration | AUROC corrupt vs clean | clean median (q25-q75) |", "|---|---|---|"]
        for name in ("in_sample", "cross_fit"):
            q = cf[name]["clean_cali_err_deg"]
            lines.append(f"| {name.replace('_', '-')} | {cf[name]['auroc']:.3f} | {q['median']:.1f}° ({q['q25']:.1f}-{q['q75']:.1f}) |")
        for f in cf["folds"]:
            lines.append(f"\nfold {f['fold']}: {f['train_clips']} train clips, held-out Acc@30° "
                         f"{100 * f['heldout']['acc_at_30']:.1f}%, median {f['heldout']['median_deg']:.1f}°")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="bench-stage1-scaling", help="work and result folder (reruns reuse it)")
    ap.add_argument("--sizes", default="24,96,384", help="numbers of training clips N, comma-separated")
    ap.add_argument("--frames", type=int, default=32, help="frames per clip")
    ap.add_argument("--render-size", type=int, default=96, help="rendered frame side in pixels")
    ap.add_argument("--image-size", type=int, default=48, help="network input side in pixels")
    ap.add_argument("--steps", type=int, default=1000, help="stage-1 optimiser steps for every N")
    ap.add_argument("--epochs", type=int, default=4, help="epochs the steps are split into")
    ap.add_argument("--batch", type=int, default=16, help="frame pairs per step")
    ap.add_argument("--heldout-test", type=int, default=300)
    ap.add_argument("--heldout-cal", type=int, default=100)
    ap.add_argument("--heldout-size", type=int, default=96, help="held-out image side in pixels")
    ap.add_argument("--crossfit-steps", type=int, default=0, help="steps per fold of the cross-fit study (0: skip it)")
    ap.add_argument("--long-steps", type=int, default=0,
                    help="also train the largest N for this many steps (a longer budget; 0: skip it)")
    ap.add_argument("--corrupt-share", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (runs at another one are kept apart)")
    ap.add_argument("--augment", action="store_true",
                    help="train with stage-1 augmentation (pair flip, colour jitter 0.3, random background); "
                         "results in results-aug.json / scaling-aug.png")
    ap.add_argument("--stage1", default="{}", metavar="JSON",
                    help='stage-1 TrainConfig settings, e.g. \'{"upright_weight": 1, "frames_per_clip": 8, "batch_size": 4}\' '
                         "(runs and results are named after them)")
    args = ap.parse_args(argv)
    try:
        args.stage1 = json.loads(args.stage1)
        assert isinstance(args.stage1, dict)
    except (ValueError, AssertionError):
        ap.error(f"--stage1 must be a JSON object of TrainConfig settings, got {args.stage1!r}")
    try:
        sizes = sorted({int(v) for v in args.sizes.split(",")})
    except ValueError:
        ap.error(f"--sizes must be comma-separated integers, got {args.sizes!r}")
    if sizes[0] < 2 or args.steps < args.epochs:
        ap.error("every N must be at least 2 and --steps at least --epochs")

    import torch

    torch.set_num_threads(args.threads)
    from builders.heldout import write_heldout

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    specs = clip_specs(sizes[-1], args.frames, args.seed, image_size=args.render_size, min_turn_deg=200.0,
                       max_turn_deg=300.0, motion_shares=[0.5, 0.5, 0.0])
    dirs = render_clips(specs, out / "clips")
    render_s = time.perf_counter() - t0
    entries = [clip_entry(d, k, args.seed) for k, d in enumerate(tqdm(dirs, desc="cropping", unit="clip", disable=None))]
    heldout = out / "heldout"
    if not (heldout / "benchmark.json").is_file():
        write_heldout(heldout, args.heldout_test, args.heldout_cal, image_size=args.heldout_size, overwrite=True)
    results: Dict[str, Any] = {"settings": vars(args), "sizes": sizes, "render_s": render_s,
                               "constant_baseline_acc_at_30": constant_baseline(heldout), "scaling": []}
    suffix = run_suffix(args) + ("" if args.steps == 1000 else f"-s{args.steps}")
    path = out / f"results{suffix}.json"
    for n in tqdm(sizes, desc="scaling", unit="N", disable=None):
        results["scaling"].append(scaling_run(n, entries, args, heldout))
        write_atomic(path, json.dumps(results, indent=1))
    if args.long_steps:
        results["long"] = scaling_run(sizes[-1], entries, args, heldout, steps=args.long_steps)
        write_atomic(path, json.dumps(results, indent=1))
    if args.crossfit_steps > 0:
        results["crossfit"] = crossfit_run(entries, args, heldout)
    results["total_s"] = time.perf_counter() - t0
    write_atomic(path, json.dumps(results, indent=1))
    plot(results, out / f"scaling{suffix}.png")
    print(markdown(results))
    print(f"\nresults: {path}\nplot: {out / f'scaling{suffix}.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
