"""The ``acciturn`` command line.

Core subcommands live here; other packages add theirs through the ``acciturn.commands``
entry-point group (each entry point is ``register(subparsers)``), which keeps ``acciturn_data``
free of imports from the heavier packages.

Names: ``SOURCE`` is a release (a folder, an ``http(s)://`` mirror or ``hf://datasets/OWNER/NAME``);
commands whose subject is the release take it as the first argument (``info``, ``verify``,
``download``; ``$ACCITURN_SOURCE`` when left out), the others as ``--release SOURCE``.

Errors: a user mistake prints one line, ``acciturn CMD: error: ...``, and exits with status 2;
``--debug`` (anywhere on the line) shows the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from importlib.metadata import entry_points
from typing import Any, Dict, List, NoReturn, Optional

from . import __version__
from .errors import AcciturnError, ConfigError

EXIT_USER_ERROR = 2


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _source(args: argparse.Namespace) -> str:
    source = args.source or os.environ.get("ACCITURN_SOURCE")
    if not source:
        raise ConfigError("no SOURCE given and ACCITURN_SOURCE is not set; give a release folder, an http(s):// "
                          "mirror or hf://datasets/OWNER/NAME")
    return source


def _cmd_info(args: argparse.Namespace) -> int:
    import numpy as np

    from .loader import open_release

    release = open_release(_source(args))
    m = release.manifest
    print(f"{m['name']} {m['version']} (schema {m['schema_version']}, written by acciturn-data {m['library_version']})")
    parent = m.get("parent")
    print(f"calibrated: {m['calibrated']}   categories: {', '.join(m['categories']) or '-'}"
          + (f"   parent: {parent['name']} {parent['version']}" if parent else ""))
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
        print("calibration error per clip (deg; < 10 is well calibrated, > 25 usually a front/back confusion):")
        for lo, hi, n in zip(edges[:-1], edges[1:], hist):
            print(f"  [{lo:>3}, {hi:>3})  {n:>5}  {'#' * int(n)}")
        print(f"  clips with cali_err_deg <= 7: {int((errs <= 7).sum())} of {len(errs)}")
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from .verify import verify_release

    source = _source(args)
    problems = verify_release(source)
    for p in problems:
        print(p, file=sys.stderr)
    if problems:
        print(f"FAILED: {len(problems)} problem(s) in {source}", file=sys.stderr)
        return 1
    from .loader import open_release
    from .ranged import view_holdings

    holdings = view_holdings(open_release(source))
    held = f" ({'; '.join(holdings.notes)})" if holdings is not None and holdings.notes else ""
    print(f"OK: {source}: every checksum, member and record verified{held}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from .errors import EvalError
    from .eval import evaluate, get_benchmark, parse_calibrate_on

    bench = get_benchmark(args.benchmark) if args.benchmark else None  # an unknown name first
    if args.list_ids:
        if not bench or not args.data:
            raise EvalError("--list-ids needs --benchmark and --data")
        cal = parse_calibrate_on(args.list_ids) if args.list_ids != "test" else None
        items = bench.calibration_items(args.data, cal[1], args.seed) if cal else bench.items(args.data)
        for it in items:
            print(it.image_id)
        return 0
    if bool(args.ground_truth) == bool(args.benchmark):
        raise EvalError("give either --benchmark NAME (with --data) or --ground-truth FILE")
    if bench and not args.data:
        raise EvalError(f"--benchmark {bench.name} needs --data")
    if not args.predictions:
        raise EvalError("--predictions FILE is required")
    report = evaluate(args.predictions, benchmark=args.benchmark, data=args.data, ground_truth=args.ground_truth,
                      calibrate_on=args.calibrate_on, unit=args.unit, convention=args.convention, seed=args.seed,
                      bootstrap=args.bootstrap, out=args.out, overwrite=args.overwrite)
    m = report["metrics"]
    unit = "pairs" if report["scored_on"] == "relative_pairs" else "items"
    cal = report.get("calibration")
    where = f"report in {args.out}" if args.out else "no report written (--out DIR writes one)"
    print(f"{report['benchmark']['name']}: Acc@30 {100 * m['acc_at_30']:.1f}%  median {m['median_deg']:.2f} deg  "
          f"(n={m['n']}) {unit} scored" + (f", {cal['n']} calibration items not scored" if cal else "") + f"; {where}")
    return 0


def _cmd_download(args: argparse.Namespace) -> int:
    import warnings

    from .loader import open_release
    from .remote import download

    out = download(_source(args), split=args.split, max_cali_err=args.max_cali_err, version=args.version, dest=args.dest,
                   whole_shards=args.whole_shards)
    release = open_release(out)
    with warnings.catch_warnings():  # download() has already warned about an empty selection
        warnings.simplefilter("ignore")
        rows = release.select(split=args.split, max_cali_err=args.max_cali_err)
    shards = len(set(rows.column("shard").to_pylist()))
    print(f"{release.name} {release.version}: {rows.num_rows} samples in {shards} shard(s) "
          f"(split {args.split or 'all'}" + (f", max_cali_err {args.max_cali_err}" if args.max_cali_err is not None else "")
          + f") ready in {out}")
    return 0


_REPO = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,95}/[A-Za-z0-9][A-Za-z0-9._-]{0,95}$")


def _repo_id(value: str) -> str:
    if not _REPO.match(value) or ".." in value or value.endswith((".", "-")):
        raise argparse.ArgumentTypeError(f"{value!r} is not OWNER/NAME (letters, digits, '-', '_', '.'; e.g. "
                                         "my-lab/acciturn-cars)")
    return value


def _cmd_publish(args: argparse.Namespace) -> int:
    from .publish import publish

    staged = publish(args.release, args.repo, dry_run=args.dry_run, out=args.out, private=args.private,
                     overwrite=args.overwrite)
    verb = "staged (dry run, nothing uploaded)" if args.dry_run else f"uploaded to hf://datasets/{args.repo}"
    print(f"{verb}: {staged}")
    return 0


def parse_overrides(items: Optional[List[str]]) -> Dict[str, Any]:
    """``["epochs=3", "lr=1e-4"]`` → ``{"epochs": 3, "lr": 0.0001}``: values are JSON, else text."""
    import json

    out: Dict[str, Any] = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ConfigError(f"--set {item}: expected KEY=VALUE (e.g. --set epochs=3 batch_size=16; "
                              "values are JSON: 3, 1e-4, true, null)")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    overrides = parse_overrides(args.set)  # checked before torch is imported
    from .baseline.train import TrainConfig, train

    cfg = TrainConfig.from_file(args.config or f"cpu_smoke_{args.stage}", overrides)
    ckpt = train(args.stage, args.release, args.out, cfg, resume=args.resume)
    print(f"{args.stage}: final weights {ckpt}")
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

    from .errors import MissingDataError
    from .writer import check_output

    if bool(args.images) == bool(args.release):
        raise ConfigError("give either --images DIR or --release SOURCE")
    if args.images and not Path(args.images).is_dir():
        raise MissingDataError(f"{args.images}: no such folder of images")
    check_output(args.out, "predictions", overwrite=args.overwrite,
                 inputs=[p for p in (args.checkpoint, args.images, args.release) if p and Path(p).exists()])
    import numpy as np
    from PIL import Image

    from .baseline.calibrate import predict_release
    from .baseline.train import load_checkpoint, predict_images
    from .eval.formats import write_rotations

    if args.release:
        preds = predict_release(args.checkpoint, args.release, split=args.split)
        ids, R = list(preds), np.stack(list(preds.values())) if preds else np.zeros((0, 3, 3))
    else:
        files = sorted(p for p in Path(args.images).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        model, state = load_checkpoint(args.checkpoint)
        R = predict_images(model, state["stage"], [Image.open(p).convert("RGB") for p in files], state["config"]["image_size"])
        ids = [p.stem for p in files]
    write_rotations(args.out, ids, R)
    print(f"{len(ids)} predictions written to {args.out}")
    return 0


def _add_source(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("source", nargs="?", metavar="SOURCE",
                   help=f"{what}: a release folder, http(s):// mirror URL or hf://datasets/OWNER/NAME[@REV] "
                        "(default: $ACCITURN_SOURCE)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="acciturn", description="Accidental Turntables dataset tools")
    parser.add_argument("--version", action="version", version=f"acciturn-data {__version__}",
                        help="print the library version and exit")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("info", help="version, counts per split, calibration-error histogram")
    _add_source(p, "the release")
    p.set_defaults(func=_cmd_info)
    p = sub.add_parser("verify", help="check every checksum, member and record")
    _add_source(p, "the release")
    p.set_defaults(func=_cmd_verify)
    p = sub.add_parser("eval", help="score pose predictions on a benchmark or a ground-truth file")
    p.add_argument("--benchmark", metavar="NAME",
                   help="pascal3d-car-voc | pascal3d-car-imagenet | turntable-heldout | synthetic-cars-heldout")
    p.add_argument("--data", metavar="DIR|SOURCE",
                   help="the benchmark's data: the PASCAL3D+_release1.1 folder, a builders.heldout folder, or the "
                        "release SOURCE for turntable-heldout (scored on relative rotations against its R_sfm)")
    p.add_argument("--ground-truth", metavar="FILE", help="ground-truth file in the prediction format (custom sets)")
    p.add_argument("--predictions", metavar="FILE", help="JSONL or CSV predictions (docs/benchmark.md)")
    p.add_argument("--calibrate-on", metavar="train:N|gt:N",
                   help="estimate the global rotation R_gt ≈ R_pred·ΔR on N seeded items: train:N (benchmarks) or "
                        "gt:N (custom ground truth; those rows are then not scored)")
    p.add_argument("--unit", default="deg", choices=["deg", "rad"], help="unit of Euler angles in rows that do not say")
    p.add_argument("--convention", default="acciturn", choices=["acciturn", "pascal3d"],
                   help="frame of R/quat in rows that do not say")
    p.add_argument("--seed", type=int, default=0, help="seed of the calibration draw and the bootstrap")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the confidence intervals")
    p.add_argument("--list-ids", metavar="test|train:N", help="print the ids to predict and exit")
    p.add_argument("--out", metavar="DIR", help="report folder (optional; without it only the summary is printed)")
    p.add_argument("--overwrite", action="store_true", help="replace a report written earlier at --out")
    p.set_defaults(func=_cmd_eval)
    p = sub.add_parser("download", help="fetch a release's manifest, index and the shards a filter needs")
    _add_source(p, "the remote release")
    p.add_argument("--split", default=None, choices=["train", "val", "test"], help="only this split (default: all)")
    p.add_argument("--max-cali-err", type=float, default=None, metavar="DEG",
                   help="only clips with a calibration error <= DEG (calibrated releases)")
    p.add_argument("--version", default=None, help="the release version to fetch (default: the source's)")
    p.add_argument("--dest", default=None, metavar="DIR", help="local release folder (default: in the cache)")
    p.add_argument("--whole-shards", action="store_true", help="fetch whole shards, not only the selected samples")
    p.set_defaults(func=_cmd_download)
    p = sub.add_parser("publish", help="upload a release to the Hub with card, croissant.json and citation")
    p.add_argument("release", metavar="SOURCE", help="the local release folder to publish")
    p.add_argument("--repo", required=True, type=_repo_id, metavar="OWNER/NAME", help="the Hub dataset repo")
    p.add_argument("--dry-run", action="store_true", help="write the staged folder only")
    p.add_argument("--out", default=None, metavar="DIR", help="staging folder (default: <release>.publish)")
    p.add_argument("--private", action="store_true", help="create the Hub repo as private")
    p.add_argument("--overwrite", action="store_true", help="replace a staging folder written earlier")
    p.set_defaults(func=_cmd_publish)
    p = sub.add_parser("train", help="train the reference baseline (needs torch)")
    p.add_argument("stage", choices=["stage1", "stage2"], help="stage1: relative pose; stage2: absolute pose (bins)")
    p.add_argument("--release", required=True, metavar="SOURCE", help="the release to train on")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder (new or empty; see --resume)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out (same stage, release and config; a complete run is left as it is)")
    p.add_argument("--config", metavar="NAME|FILE",
                   help="JSON file or a shipped name: paper_stage1, paper_stage2, cpu_smoke_stage1, cpu_smoke_stage2 "
                        "(default: cpu_smoke_<stage>)")
    p.add_argument("--set", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="override config keys (JSON values), e.g. --set epochs=3 lr=1e-4 max_cali_err=null")
    p.set_defaults(func=_cmd_train)
    p = sub.add_parser("calibrate", help="calibrate a release with a stage-1 checkpoint (writes a new version)")
    p.add_argument("--release", required=True, metavar="SOURCE", help="the uncalibrated release")
    p.add_argument("--checkpoint", required=True, metavar="FILE", help="a stage-1 model.pt of acciturn train")
    p.add_argument("--out", required=True, metavar="DIR", help="folder of the calibrated release")
    p.add_argument("--version", default=None,
                   help="version of the calibrated release (default: the input's with the minor number bumped; "
                        "never the input's own)")
    p.add_argument("--refine", action="store_true", help="Procrustes refinement after the candidate search")
    p.add_argument("--overwrite", action="store_true", help="replace a release written earlier at --out")
    p.set_defaults(func=_cmd_calibrate)
    p = sub.add_parser("predict", help="write a checkpoint's predictions in the evaluator's format")
    p.add_argument("--checkpoint", required=True, metavar="FILE", help="a model.pt of acciturn train")
    p.add_argument("--images", metavar="DIR", help="folder of images (ids are file stems)")
    p.add_argument("--release", metavar="SOURCE", help="release to predict (ids are sample keys)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"], help="split of --release (default: test)")
    p.add_argument("--out", required=True, metavar="FILE", help="predictions file (JSONL)")
    p.add_argument("--overwrite", action="store_true", help="replace a prediction file written earlier at --out")
    p.set_defaults(func=_cmd_predict)
    for ep in sorted(entry_points(group="acciturn.commands"), key=lambda e: e.name):
        ep.load()(sub)
    for name, p in sub.choices.items():  # --debug after the command too, on every command
        if not any("--debug" in a.option_strings for a in p._actions):
            p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback of an error")
    return parser


def _user_error(exc: BaseException) -> bool:
    """Errors that report a problem of the input rather than a bug: the library's
    :class:`AcciturnError`, and the builtin kinds that modules outside it still raise for bad
    input (a missing file, a bad clip list)."""
    return isinstance(exc, (AcciturnError, OSError, ValueError, RuntimeError))


def _one_line(exc: BaseException) -> str:
    text = getattr(exc, "cli_message", None) or str(exc) or type(exc).__name__
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    if len(lines) > 1:
        return f"{lines[0]} (and {len(lines) - 1} more line(s); --debug shows all)"
    return lines[0] if lines else type(exc).__name__


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # the reader went away (e.g. `acciturn info | head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"acciturn {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug or not _user_error(exc):
            raise
        print(f"acciturn {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
