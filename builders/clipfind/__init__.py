"""Find the turning segments of long videos and write them as a clip list for the builder.

``acciturn clips find VIDEO_OR_LIST --out clips.csv`` (or ``python -m builders.clipfind
VIDEO_OR_LIST --out clips.csv``); in Python :func:`find_clips` (many videos, resumable, local
pool or Ray) and :func:`find_in_video` (one video). Stages, one module each: :mod:`.frames`
(streaming decode), :mod:`.shots` (cuts, blends, camera motion), :mod:`.track` (the object to
follow), :mod:`.turn` (how much it turns), :mod:`.find` (one video), :mod:`.sheet` (contact
sheet), :mod:`.run` (many videos, the CSV). Times are seconds (``frame number / frame rate``),
sizes pixels, angles degrees. See docs/clipfind.md.

This module keeps its imports light: ``register`` is imported by ``acciturn --help``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, Optional, Sequence

from ..arguments import positive_int

__all__ = ["find_clips", "find_in_video", "register", "main"]


def find_clips(*args: Any, **kwargs: Any) -> Any:
    """See :func:`builders.clipfind.run.find_clips`."""
    from .run import find_clips as _find_clips

    return _find_clips(*args, **kwargs)


def find_in_video(*args: Any, **kwargs: Any) -> Any:
    """See :func:`builders.clipfind.find.find_in_video`."""
    from .find import find_in_video as _find

    return _find(*args, **kwargs)


def _non_negative(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        x = -1.0
    if not x >= 0:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number of at least 0")
    return x


def add_find_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``clips find``."""
    p.add_argument("source", metavar="VIDEO_OR_LIST",
                   help="a video, a folder of videos, or a list (.txt: one path a line; .csv/.jsonl with a path column)")
    p.add_argument("--out", required=True, metavar="CLIPS.csv", help="clip list to write (CSV; header only when nothing is found)")
    p.add_argument("--category", default="car", help="category written in every row (default car)")
    p.add_argument("--source-url", default=None, help="source_url for videos whose list gives none")
    p.add_argument("--license", default=None, help="license for videos whose list gives none")
    p.add_argument("--min-turn", type=_non_negative, default=None, metavar="DEG",
                   help="least estimated turn of a segment, degrees (default 150: the paper's clips turn >= 180 deg, "
                        "the estimate runs up to ~25%% short)")
    p.add_argument("--min-length", type=_non_negative, default=None, metavar="S",
                   help="shortest segment, seconds (default 2)")
    p.add_argument("--fps", type=_non_negative, default=None, help="analysis frames per second (default 10)")
    p.add_argument("--work", default=None, metavar="DIR", help="work folder of per-video results (default <out>.work)")
    p.add_argument("--workers", type=positive_int, default=1, metavar="N", help="videos searched at the same time")
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local: a process pool of --workers (default); ray: one Ray task per video")
    p.add_argument("--no-sheets", action="store_true", help="do not write contact sheets (<out stem>.sheets/*.png)")
    p.add_argument("--segmenter", choices=("static-background", "maskrcnn"), default="static-background",
                   help="how the object is found: against the still camera's background (default), or Mask R-CNN's "
                        "instances of --category (needs its weights: --maskrcnn-weights or the torch hub cache)")
    p.add_argument("--maskrcnn-weights", default=None, metavar="FILE", help="torchvision Mask R-CNN (COCO) weights file")


def run_find(args: argparse.Namespace) -> int:
    """Handler of ``clips find``: prints one line per video and where the clip list went."""
    from .find import FindParams
    from .run import find_clips as _find_clips

    params = FindParams()
    params.track.segmenter, params.track.category = args.segmenter, args.category
    params.track.maskrcnn_weights = args.maskrcnn_weights
    if args.fps:
        params.fps = args.fps
    if args.min_turn is not None:
        params.turn.min_turn_deg = args.min_turn
    if args.min_length is not None:
        params.turn.min_length_s = args.min_length
    results = _find_clips(args.source, args.out, work=args.work, workers=args.workers, executor=args.executor,
                          params=params, sheets=not args.no_sheets, category=args.category, source_url=args.source_url,
                          license=args.license)
    for r in results:
        print(r["message"])
    n = sum(len(r["rows"]) for r in results)
    print(f"clip list: {args.out} ({n} segment(s) from {len(results)} video(s))")
    return 0


def register(sub: Any) -> None:
    """``acciturn clips find`` (entry point ``acciturn.commands``: ``clips = "builders.clipfind:register"``)."""
    p = sub.add_parser("clips", help="find the turning segments of long videos (writes a clip list for acciturn build)")
    csub = p.add_subparsers(dest="clips_command", metavar="{find}", required=True)
    f = csub.add_parser("find", help="shot boundaries, the object to follow, its turning segments -> clips.csv")
    add_find_arguments(f)
    f.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback of an error")
    f.set_defaults(func=run_find)
    p.set_defaults(func=run_find)  # `find` is the group's one subcommand, and it is required


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m builders.clipfind VIDEO_OR_LIST --out clips.csv``: the same as ``acciturn
    clips find``; a mistake prints one line (``--debug``: the traceback)."""
    ap = argparse.ArgumentParser(prog="python -m builders.clipfind",
                                 description="find the turning segments of long videos and write a clip list")
    add_find_arguments(ap)
    ap.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = ap.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        return run_find(args)
    except (OSError, ValueError, RuntimeError) as exc:
        if args.debug:
            raise
        print(f"{ap.prog}: error: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}",
              file=sys.stderr)
        return 2
