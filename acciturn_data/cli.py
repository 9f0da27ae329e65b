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
