"""The ``acciturn`` command line.

Core subcommands live here (``info``, ``verify``); other packages add theirs through the
``acciturn.commands`` entry-point group (each entry point is ``register(subparsers)``), which
keeps ``acciturn_data`` free of imports from the heavier packages.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points
from typing import List, Optional

import numpy as np

from . import __version__


def _cmd_info(args: argparse.Namespace) -> int:
    from .loader import open_release

    release = open_release(args.source)
    m = release.manifest
    print(f"{m['name']} {m['version']} (schema {m['schema_version']}, written by acciturn-data {m['library_version']})")
    print(f"calibrated: {m['calibrated']}   categories: {', '.join(m['categories']) or '-'}")
    print(f"{'split':<8}{'videos':>8}{'samples':>10}{'shards':>8}")
    for split, info in m["splits"].items():
        print(f"{split:<8}{info['videos']:>8}{info['samples']:>10}{info['shards']:>8}")
    statuses = release.videos.column("status").to_pylist()
    print("clips by status: " + ", ".join(f"{s}={statuses.count(s)}" for s in sorted(set(statuses))))
    if m["calibrated"]:
        errs = np.array([e for e, s in zip(release.videos.column("cali_err_deg").to_pylist(), statuses)
                         if s == "ok" and e is not None])
        edges = [0, 2, 5, 7, 10, 15, 20, 25, 30, 45, 90, 180]
        hist, _ = np.histogram(errs, bins=edges)
        print("calibration error per clip (deg):")
        for lo, hi, n in zip(edges[:-1], edges[1:], hist):
            print(f"  [{lo:>3}, {hi:>3})  {n:>5}  {'#' * int(n)}")
        print(f"  clips with cali_err_deg <= 7: {int((errs <= 7).sum())} of {len(errs)}")
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from .verify import verify_release

    problems = verify_release(args.source)
    for p in problems:
        print(p, file=sys.stderr)
    if problems:
        print(f"FAILED: {len(problems)} problem(s) in {args.source}", file=sys.stderr)
        return 1
    print(f"OK: {args.source}: every checksum, member and record verified")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from .eval import evaluate, get_benchmark, parse_calibrate_on

    if args.list_ids:
        if not args.benchmark or not args.data:
            raise ValueError("--list-ids needs --benchmark and --data")
        bench = get_benchmark(args.benchmark)
        cal = parse_calibrate_on(args.list_ids) if args.list_ids != "test" else None
        items = bench.calibration_items(args.data, cal[1], args.seed) if cal else bench.items(args.data)
        for it in items:
            print(it.image_id)
        return 0
    if not args.predictions or not args.out:
        raise ValueError("--predictions and --out are required")
    if bool(args.ground_truth) == bool(args.benchmark):
        raise ValueError("give either --benchmark (with --data) or --ground-truth")
    report = evaluate(args.predictions, benchmark=args.benchmark, data=args.data, ground_truth=args.ground_truth,
                      calibrate_on=args.calibrate_on, unit=args.unit, convention=args.convention, seed=args.seed,
                      bootstrap=args.bootstrap, out=args.out, overwrite=args.overwrite)
    m = report["metrics"]
    print(f"{report['benchmark']['name']}: Acc@30 {100 * m['acc_at_30']:.1f}%  median {m['median_deg']:.2f} deg  "
          f"(n={m['n']}); report in {args.out}")
    return 0


def _cmd_download(args: argparse.Namespace) -> int:
    from .remote import download

    out = download(args.source, split=args.split, max_cali_err=args.max_cali_err, version=args.version, dest=args.dest)
    print(f"release ready in {out}")
    return 0


def _cmd_publish(args: argparse.Namespace) -> int:
    from .publish import publish

    staged = publish(args.release, args.repo, dry_run=args.dry_run, out=args.out, private=args.private,
                     overwrite=args.overwrite)
    verb = "staged (dry run, nothing uploaded)" if args.dry_run else f"uploaded to hf://datasets/{args.repo}"
    print(f"{verb}: {staged}")
    return 0


def _overrides(pairs: List[str]) -> dict:
    import json

    out = {}
    for item in pairs or []:
        key, _, value = item.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    from .baseline.train import TrainConfig, train

    cfg = TrainConfig.from_file(args.config or f"cpu_smoke_{args.stage}", _overrides(args.set))
    ckpt = train(args.stage, args.release, args.out, cfg)
    print(f"{args.stage}: checkpoint {ckpt}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from .writer import check_output, sha256_file

    check_output(args.out, "release", overwrite=args.overwrite, inputs=[args.release, args.checkpoint])
    from .baseline.calibrate import calibrate_release, predict_release

    preds = predict_release(args.checkpoint, args.release, split=None, require_stage="stage1")
    out = calibrate_release(args.release, args.out, preds, version=args.version,
                            checkpoint_sha256=sha256_file(args.checkpoint), refine=args.refine, overwrite=args.overwrite)
    print(f"calibrated release written to {out}")
    return _cmd_info(argparse.Namespace(source=str(out)))


def _cmd_predict(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .writer import check_output

    if bool(args.images) == bool(args.release):
        raise ValueError("give either --images DIR or --release SOURCE")
    check_output(args.out, "predictions", overwrite=args.overwrite,
                 inputs=[p for p in (args.checkpoint, args.images, args.release) if p and Path(p).exists()])
    from PIL import Image

    from .baseline.calibrate import predict_release
    from .baseline.train import load_checkpoint, predict_images
    from .eval.formats import write_rotations

    if args.release:
        preds = predict_release(args.checkpoint, args.release, split=args.split)
        ids, R = list(preds), np.stack(list(preds.values()))
    else:
        files = sorted(p for p in Path(args.images).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        model, state = load_checkpoint(args.checkpoint)
        R = predict_images(model, state["stage"], [Image.open(p).convert("RGB") for p in files], state["config"]["image_size"])
        ids = [p.stem for p in files]
    write_rotations(args.out, ids, R)
    print(f"{len(ids)} predictions written to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="acciturn", description="Accidental Turntables dataset tools")
    parser.add_argument("--version", action="version", version=f"acciturn-data {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="version, counts per split, calibration-error histogram")
    p.add_argument("source")
    p.set_defaults(func=_cmd_info)
    p = sub.add_parser("verify", help="check every checksum, member and record")
    p.add_argument("source")
    p.set_defaults(func=_cmd_verify)
    p = sub.add_parser("eval", help="score pose predictions on a benchmark or a ground-truth file")
    p.add_argument("--benchmark", help="pascal3d-car-voc | pascal3d-car-imagenet | turntable-heldout")
    p.add_argument("--data", help="PASCAL3D+_release1.1 folder, or a release for turntable-heldout")
    p.add_argument("--ground-truth", help="ground-truth file in the prediction format (custom sets)")
    p.add_argument("--predictions", help="JSONL or CSV predictions")
    p.add_argument("--calibrate-on", help="train:N (benchmarks) or gt:N: estimate the global rotation on N seeded items")
    p.add_argument("--unit", default="deg", choices=["deg", "rad"], help="default unit of Euler angles")
    p.add_argument("--convention", default="acciturn", choices=["acciturn", "pascal3d"], help="default frame of R/quat")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the confidence intervals")
    p.add_argument("--list-ids", metavar="test|train:N", help="print the ids to predict and exit")
    p.add_argument("--out", help="report folder")
    p.add_argument("--overwrite", action="store_true", help="replace a report written earlier at --out")
    p.set_defaults(func=_cmd_eval)
    p = sub.add_parser("download", help="fetch a release's manifest, index and the shards a filter needs")
    p.add_argument("source", help="http(s):// mirror URL(s) or hf://datasets/OWNER/NAME[@REV]")
    p.add_argument("--split", default=None)
    p.add_argument("--max-cali-err", type=float, default=None)
    p.add_argument("--version", default=None)
    p.add_argument("--dest", default=None, help="local release folder (default: in the cache)")
    p.set_defaults(func=_cmd_download)
    p = sub.add_parser("publish", help="upload a release to the Hub with card, croissant.json and citation")
    p.add_argument("release")
    p.add_argument("--repo", required=True, help="OWNER/NAME of the dataset repo")
    p.add_argument("--dry-run", action="store_true", help="write the staged folder only")
    p.add_argument("--out", default=None, help="staging folder (default: <release>.publish)")
    p.add_argument("--private", action="store_true")
    p.add_argument("--overwrite", action="store_true", help="replace a staging folder written earlier")
    p.set_defaults(func=_cmd_publish)
    p = sub.add_parser("train", help="train the reference baseline (needs torch)")
    p.add_argument("stage", choices=["stage1", "stage2"])
    p.add_argument("--release", required=True)
    p.add_argument("--out", required=True, help="run folder; rerunning resumes from its last checkpoint")
    p.add_argument("--config", help="JSON file or a shipped name: paper_stage1, paper_stage2, cpu_smoke_stage1, cpu_smoke_stage2")
    p.add_argument("--set", nargs="*", metavar="KEY=VALUE", help="override config keys (JSON values)")
    p.set_defaults(func=_cmd_train)
    p = sub.add_parser("calibrate", help="calibrate a release with a stage-1 checkpoint (writes a new version)")
    p.add_argument("--release", required=True)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--version", default=None, help="version of the new release (default: minor bump)")
    p.add_argument("--refine", action="store_true", help="Procrustes refinement after the candidate search")
    p.add_argument("--overwrite", action="store_true", help="replace a release written earlier at --out")
    p.set_defaults(func=_cmd_calibrate)
    p = sub.add_parser("predict", help="write a checkpoint's predictions in the evaluator's format")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--images", help="folder of images (ids are file stems)")
    p.add_argument("--release", help="release source (ids are sample keys)")
    p.add_argument("--split", default="test")
    p.add_argument("--out", required=True, help="predictions file (JSONL)")
    p.add_argument("--overwrite", action="store_true", help="replace a prediction file written earlier at --out")
    p.set_defaults(func=_cmd_predict)
    for ep in sorted(entry_points(group="acciturn.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (RuntimeError, ValueError, FileNotFoundError, FileExistsError) as exc:
        print(f"acciturn {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
