"""``acciturn train`` and ``acciturn predict``: their parsers and handlers (listed in
:data:`acciturn_data.cli.COMMANDS`). Torch is imported by the handlers, never with this module,
and a mistake in the arguments is reported before it is."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, List, Optional

from ..errors import ConfigError, MissingDataError


def parse_overrides(items: Optional[List[str]]) -> Dict[str, Any]:
    """``["epochs=3", "lr=1e-4"]`` → ``{"epochs": 3, "lr": 0.0001}``: values are JSON, else text."""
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
    from .train import TrainConfig, train

    cfg = TrainConfig.from_file(args.config or f"cpu_smoke_{args.stage}", overrides)
    ckpt = train(args.stage, args.release, args.out, cfg, resume=args.resume)
    print(f"{args.stage}: final weights {ckpt}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from ..outputs import check_output

    if bool(args.images) == bool(args.release):
        raise ConfigError("give either --images DIR or --release SOURCE")
    if args.images and not Path(args.images).is_dir():
        raise MissingDataError(f"{args.images}: no such folder of images")
    check_output(args.out, "predictions", overwrite=args.overwrite,
                 inputs=[p for p in (args.checkpoint, args.images, args.release) if p and Path(p).exists()])
    from .predict import write_predictions

    n = write_predictions(args.checkpoint, args.out, images=args.images or None, release=args.release or None,
                          split=args.split)
    print(f"{n} predictions written to {args.out}")
    return 0


def register_train(sub: Any) -> None:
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


def register_predict(sub: Any) -> None:
    p = sub.add_parser("predict", help="write a checkpoint's predictions in the evaluator's format")
    p.add_argument("--checkpoint", required=True, metavar="FILE", help="a model.pt of acciturn train")
    p.add_argument("--images", metavar="DIR", help="folder of images (ids are file stems)")
    p.add_argument("--release", metavar="SOURCE", help="release to predict (ids are sample keys)")
    p.add_argument("--split", default="test", choices=["train", "val", "test"], help="split of --release (default: test)")
    p.add_argument("--out", required=True, metavar="FILE", help="predictions file (JSONL)")
    p.add_argument("--overwrite", action="store_true", help="replace a prediction file written earlier at --out")
    p.set_defaults(func=_cmd_predict)
