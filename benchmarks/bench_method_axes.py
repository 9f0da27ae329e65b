"""The calibration filter where stage 1 carries its frame over to new clips: the method
experiment on the fixture's axis drawings (``acciturn experiment method --size axes``).

Builds 40 clips × 24 frames of axis drawings (64 px, trained at 32 px; 32 train, 8 val), corrupts 30% of the
training clips' SfM rotations (:mod:`builders.corrupt`: flip, scale or noise), trains stage 1,
calibrates every clip, trains stage 2 at ``max_cali_err`` none / 30 / 15 / 7 and scores every
model on a held-out release of 12 new clips (one global rotation fitted on half of its clips,
scored on the other half; the same protocol chooses ``max_cali_err`` on the val clips). Prints
the measured numbers: AUROC of ``cali_err_deg`` separating corrupted from clean training clips,
the chosen ``max_cali_err`` and the held-out Acc@30° gain of that filter over no filter.

    python benchmarks/bench_method_axes.py --out bench-method-axes [--settings FILE] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from builders.experiment import run_experiment  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="bench-method-axes", help="experiment folder (reruns resume)")
    parser.add_argument("--size", default="axes", choices=["axes", "axes-tiny"])
    parser.add_argument("--settings", default=None, help="JSON object of settings overrides by section")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--overwrite", action="store_true", help="rerun the folder with other settings")
    args = parser.parse_args()
    overrides = json.loads(Path(args.settings).read_text()) if args.settings else None
    report = run_experiment(args.size, args.out, threads=args.threads, overwrite=args.overwrite, overrides=overrides)
    m = report["measured"]
    summary = {"auroc_cali_err_corrupt_vs_clean": m["cali_err_auroc_injected"],
               "chosen_max_cali_err_on_val": m["chosen_max_cali_err"],
               "filter_gain_heldout_acc_points": m["filter_gain_acc_points"],
               "stage1_heldout_acc_at_30": m["stage1_heldout_acc_at_30"],
               "stage2_heldout_acc_at_30": m["stage2_heldout_acc_at_30"], "models": report["models"],
               "clips": report["clips"], "seconds": report["seconds"]}
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
