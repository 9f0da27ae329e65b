"""The ``acciturn`` command line.

Every subcommand registers the same way: a ``register(subparsers)`` function that adds its
parser and sets its handler (``func``). The library's own are listed in :data:`COMMANDS`; other
packages add theirs through the ``acciturn.commands`` entry-point group (``builders`` adds
``build``, ``calibrate`` and ``experiment``), which keeps ``acciturn_data`` free of imports
from the heavier packages. Handlers parse and call library functions; torch and the other heavy
imports happen inside them, so ``acciturn --help`` imports no torch. A command line that names
a command loads only that command's registration (``acciturn info REL`` never imports the
builders); ``acciturn --help`` and an unknown command load every registration, which is why
each registering module keeps its own imports light.

Names: ``SOURCE`` is a release (a folder, an ``http(s)://`` mirror or ``hf://datasets/OWNER/NAME``);
commands whose subject is the release take it as the first argument (``info``, ``verify``,
``download``; ``$ACCITURN_SOURCE`` when left out), the others as ``--release SOURCE``.

Errors: a user mistake prints one line, ``acciturn CMD: error: ...``, and exits with status 2;
``--debug`` (anywhere on the line) shows the traceback instead. A warning raised while a
command runs prints as one line too, ``acciturn CMD: warning: ...`` (``--debug``: Python's own
format, with the source line). Progress bars go to stderr (:mod:`acciturn_data.progress`).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
import warnings
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import Any, Dict, Iterator, List, NoReturn, Optional, Sequence

from . import __version__
from .errors import AcciturnError, AcciturnWarning, ConfigError, MissingDataError, SelectionError
from .summary import release_summary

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
    print(release_summary(_source(args)))
    return 0


def _is_url(source: str) -> bool:
    return "://" in source


def _holdings_note(release: Any) -> Optional[str]:
    """What a download folder that verify checked does not hold (None for a whole release), from
    :func:`~acciturn_data.release.download_holdings`: the holdings verify itself went by."""
    from .release import download_holdings

    held = download_holdings(release)
    if held is None or not (held.absent or held.partial):
        return None
    absent = sorted(held.absent)
    whole = [s for s in release.index.column("shard").to_pylist() if s not in held.partial and s not in held.absent]
    n_held = len(whole) + sum(len(keys) for keys in held.partial.values())  # what verify checked: all but the absent
    note = (f"a partial download: holds {n_held} of {release.index.num_rows} samples; not held: {len(absent)} shard(s) "
            "not downloaded")
    if absent:
        note += f" ({', '.join(absent[:3])}{', ...' if len(absent) > 3 else ''})"
    if held.partial:
        note += f", the other samples of {len(held.partial)} partial shard(s)"
    return note


def _cmd_verify(args: argparse.Namespace) -> int:
    from .verify import verify_release

    source = _source(args)
    if not _is_url(source) and not Path(source).is_dir():  # no release to check: a mistake, as for `info`
        raise MissingDataError(f"{source}: no such release directory" if not Path(source).exists()
                               else f"{source}: is a file, not a release directory")
    problems = verify_release(source)
    for p in problems:
        print(p, file=sys.stderr)
    if problems:
        print(f"FAILED: {len(problems)} problem(s) in {source}", file=sys.stderr)
        return 1
    from .loader import open_release

    note = _holdings_note(open_release(source))
    print(f"OK: {source}: every checksum, member and record verified" + (f" ({note})" if note else ""))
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
    from .errors import EmptySelectionWarning
    from .loader import open_release
    from .downloads import download
    from .transfer import TransferConfig

    transfer = TransferConfig(offline=True if args.offline else None)  # the environment, read once, and the flags
    try:  # a filter that selects nothing is a mistake here: nothing would be fetched, and nothing is written
        with warnings.catch_warnings():
            warnings.simplefilter("error", EmptySelectionWarning)
            out = download(_source(args), split=args.split, max_cali_err=args.max_cali_err, version=args.version,
                           dest=args.dest, whole_shards=args.whole_shards, transfer=transfer)
    except EmptySelectionWarning as exc:
        raise SelectionError(f"{exc}; nothing downloaded") from None
    release = open_release(out)
    with warnings.catch_warnings():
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
    if not args.dry_run:
        print(f"uploaded to hf://datasets/{args.repo}: {staged}")
    elif args.out:
        print(f"staged (dry run, nothing uploaded): {staged}")
    else:
        print(f"staged (dry run, nothing uploaded) in a temporary folder: {staged} (--out DIR stages elsewhere; "
              f"remove it when done: rm -rf {staged})")
    return 0


def _add_source(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("source", nargs="?", metavar="SOURCE",
                   help=f"{what}: a release folder, http(s):// mirror URL or hf://datasets/OWNER/NAME[@REV] "
                        "(default: $ACCITURN_SOURCE)")


def _register_info(sub: Any) -> None:
    p = sub.add_parser("info", help="version, counts per split, calibration-error histogram")
    _add_source(p, "the release")
    p.set_defaults(func=_cmd_info)


def _register_verify(sub: Any) -> None:
    p = sub.add_parser("verify", help="check every checksum, member and record")
    _add_source(p, "the release")
    p.set_defaults(func=_cmd_verify)


def _register_eval(sub: Any) -> None:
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


def _register_download(sub: Any) -> None:
    p = sub.add_parser("download", help="fetch a release's manifest, index and the shards a filter needs")
    _add_source(p, "the remote release")
    p.add_argument("--split", default=None, choices=["train", "val", "test"], help="only this split (default: all)")
    p.add_argument("--max-cali-err", type=float, default=None, metavar="DEG",
                   help="only clips with a calibration error <= DEG (calibrated releases)")
    p.add_argument("--version", default=None, help="the release version to fetch (default: the source's)")
    p.add_argument("--dest", default=None, metavar="DIR", help="local release folder (default: in the cache)")
    p.add_argument("--whole-shards", action="store_true", help="fetch whole shards, not only the selected samples")
    p.add_argument("--offline", action="store_true",
                   help="fetch nothing: make the folder from the cache only (as ACCITURN_OFFLINE=1)")
    p.set_defaults(func=_cmd_download)


def _register_publish(sub: Any) -> None:
    p = sub.add_parser("publish", help="upload a release to the Hub with card, croissant.json and citation")
    p.add_argument("release", metavar="SOURCE", help="the local release folder to publish")
    p.add_argument("--repo", required=True, type=_repo_id, metavar="OWNER/NAME", help="the Hub dataset repo")
    p.add_argument("--dry-run", action="store_true", help="write the staged folder only (and print where)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="staging folder (default: <release>.publish; with --dry-run a new temporary folder)")
    p.add_argument("--private", action="store_true", help="create the Hub repo as private")
    p.add_argument("--overwrite", action="store_true", help="replace a staging folder written earlier")
    p.set_defaults(func=_cmd_publish)


COMMAND_GROUP = "acciturn.commands"
# the library's own subcommands, in the order of --help: name -> its register(subparsers), written
# as an entry point's value; other packages' come from the COMMAND_GROUP entry points
COMMANDS: Dict[str, str] = {
    "info": "acciturn_data.cli:_register_info",
    "verify": "acciturn_data.cli:_register_verify",
    "eval": "acciturn_data.cli:_register_eval",
    "download": "acciturn_data.cli:_register_download",
    "publish": "acciturn_data.cli:_register_publish",
    "train": "acciturn_data.baseline.commands:register_train",
    "predict": "acciturn_data.baseline.commands:register_predict",
}


def commands() -> List[EntryPoint]:
    """Every subcommand's registration: :data:`COMMANDS`, then the installed ``acciturn.commands``
    entry points by name (a name of the library's own is not taken over)."""
    own = [EntryPoint(name, value, COMMAND_GROUP) for name, value in COMMANDS.items()]
    installed = sorted((ep for ep in entry_points(group=COMMAND_GROUP) if ep.name not in COMMANDS), key=lambda e: e.name)
    return own + installed


def _named_command(argv: Sequence[str], names: Sequence[str]) -> Optional[str]:
    """The command ``argv`` names (its first argument that is not an option), when it is one of
    ``names``; None otherwise (no command, ``--help``, an unknown name)."""
    for arg in argv:
        if arg in ("-h", "--help", "--version"):
            return None
        if not arg.startswith("-"):
            return arg if arg in names else None
    return None


def build_parser(argv: Optional[Sequence[str]] = None) -> argparse.ArgumentParser:
    """The ``acciturn`` parser. With ``argv`` naming a command, only that command is registered
    (its module alone is imported); otherwise every command is, for ``--help`` and for the
    list of choices an unknown command is told."""
    parser = _Parser(prog="acciturn", description="Accidental Turntables dataset tools")
    parser.add_argument("--version", action="version", version=f"acciturn-data {__version__}",
                        help="print the library version and exit")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    registrations = commands()
    chosen = _named_command(argv, [ep.name for ep in registrations]) if argv is not None else None
    for ep in registrations:
        if chosen is not None and ep.name != chosen:
            continue
        ep.load()(sub)
        if ep.name not in sub.choices:
            raise RuntimeError(f"{ep.group} entry point {ep.name} = {ep.value} did not add the command {ep.name!r}")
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
    """The error as one line: its first line, joined with the next when the first only
    introduces it (ends with ``:``), so that the reason is always on the line."""
    text = getattr(exc, "cli_message", None) or str(exc) or type(exc).__name__
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    if len(lines) > 1 and lines[0].endswith(":"):
        lines[:2] = [f"{lines[0]} {lines[1]}"]
    if len(lines) > 1:
        return f"{lines[0]} (and {len(lines) - 1} more line(s); --debug shows all)"
    return lines[0] if lines else type(exc).__name__


@contextlib.contextmanager
def _warnings_as_lines(command: str) -> Iterator[None]:
    """While a command runs, print each warning as one line on stderr,
    ``acciturn CMD: warning: MESSAGE`` (a warning that is not the library's also names its
    category), instead of Python's format with the file, line and source line."""
    def show(message: Any, category: type, filename: str, lineno: int, file: Any = None, line: Any = None) -> None:
        text = " ".join(part.strip() for part in str(message).splitlines() if part.strip())
        kind = "" if issubclass(category, AcciturnWarning) else f" ({category.__name__})"
        print(f"acciturn {command}: warning: {text}{kind}", file=file or sys.stderr)

    saved = warnings.showwarning
    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = saved


def main(argv: Optional[List[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    try:
        if args.debug:
            return int(args.func(args) or 0)
        with _warnings_as_lines(args.command):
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
