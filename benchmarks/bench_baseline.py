"""Baseline benchmarks on CPU (or the GPU when there is one):

1. Training throughput (images/s, forward + backward + Adam step) of the stage-2 network with
   ResNet-18 and ResNet-50 at 224 px, batch --batch.
2. The method end to end on a synthetic release with ground truth (rotations drawn as the
   object's axes, ``acciturn_data.testing.make_release``): stage 1 on train clips, calibration
   of the release with the stage-1 model, stage 2 on ``max_cali_err`` clips, then Acc@30° and
   median error of both stages on the held-out test clips after one global calibration
   (``R_gt ≈ R_pred @ ΔR``, estimated on --calib-n test items, seeded).

    python benchmarks/bench_baseline.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import acciturn_data
from acciturn_data.baseline.calibrate import predict_release
from acciturn_data.baseline.models import build_model
from acciturn_data.baseline.train import TrainConfig, train
from acciturn_data.hashing import sha256_file
from acciturn_data.eval import evaluate, write_rotations
from builders.calibrate import calibrate_release
from acciturn_data.testing import make_release


def throughput(backbone: str, batch: int, steps: int) -> float:
    model = build_model("stage2", backbone, "random")
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    x = torch.randn(batch, 3, 224, 224)
    idx = torch.zeros(batch, 3, dtype=torch.long)
    from acciturn_data.baseline.losses import bin_loss

    off = torch.rand(batch, 3)
    for k in range(steps + 1):
        if k == 1:
            t = time.perf_counter()
        loss = bin_loss(model(x), idx, off)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return batch * steps / (time.perf_counter() - t)


def method(tmp: Path, args: argparse.Namespace) -> dict:
    n = args.videos
    if args.release:  # e.g. a release built from rendered meshes by `acciturn build`
        src = Path(args.release)
    else:
        splits = ["test" if v % 5 == 4 else "train" for v in range(n)]
        src = make_release(tmp / "src", videos=n, frames=args.frames, image_size=64, calibrated=False, splits=splits, seed=3)
    base = dict(backbone="resnet18", init="random", image_size=64, batch_size=32, num_workers=0, lr=1e-3,
                checkpoint_every=0, seed=0)
    t0 = time.perf_counter()
    ck1 = train("stage1", str(src), tmp / "stage1", TrainConfig(**base, epochs=args.epochs1,
                                                                pairs={"pairs_per_video": 4 * args.frames}))
    t1 = time.perf_counter()
    preds = predict_release(ck1, str(src), split=None)
    cal = calibrate_release(str(src), tmp / "cal", preds, checkpoint_sha256=sha256_file(ck1))
    videos = acciturn_data.open_release(cal).videos.to_pylist()
    errs = [v["cali_err_deg"] for v in videos if v["split"] == "train" and v["status"] == "ok"]
    threshold = args.max_cali_err
    ck2 = train("stage2", str(cal), tmp / "stage2", TrainConfig(**base, epochs=args.epochs2, max_cali_err=threshold,
                                                                max_inplane_deg=0.0, flip=False))
    t2 = time.perf_counter()
    test = acciturn_data.load("test", source=cal)
    gt = write_rotations(tmp / "gt.jsonl", test.keys, np.stack([s["R_gt"] for s in test]))
    results = {}
    for name, ck in (("stage1", ck1), ("stage2", ck2)):
        p = predict_release(ck, str(cal), split="test")
        path = write_rotations(tmp / f"{name}.jsonl", list(p), np.stack(list(p.values())))
        rep = evaluate(path, ground_truth=gt, calibrate_on=f"gt:{args.calib_n}", bootstrap=1000)
        results[name] = {k: rep["metrics"][k] for k in ("n", "acc_at_30", "median_deg", "ci95")}
        results[name]["global_fit_error_deg"] = rep["calibration"]["fit_error_deg"]
    return {"release": str(args.release or "acciturn_data.testing.make_release"), "videos": len(videos),
            "frames": args.frames, "train_clip_cali_err_deg": {"median": float(np.median(errs)),
            "share_within_threshold": float(np.mean(np.array(errs) <= threshold))}, "max_cali_err": threshold,
            "stage1_train_s": t1 - t0, "stage2_train_s": t2 - t1, "results": results}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--videos", type=int, default=30)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--epochs1", type=int, default=6)
    parser.add_argument("--epochs2", type=int, default=6)
    parser.add_argument("--max-cali-err", type=float, default=30.0)
    parser.add_argument("--calib-n", type=int, default=50)
    parser.add_argument("--skip-method", action="store_true")
    parser.add_argument("--release", default=None, help="run the method on this (uncalibrated) release instead of the fixture")
    parser.add_argument("--skip-throughput", action="store_true")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"device": "cuda" if torch.cuda.is_available() else "cpu", "threads": torch.get_num_threads()}
    if not args.skip_throughput:
        res["throughput_images_per_s_224"] = {b: throughput(b, args.batch, args.steps) for b in ("resnet18", "resnet50")}
    if not args.skip_method:
        with tempfile.TemporaryDirectory() as tmp:
            res["method"] = method(Path(tmp), args)
    (out / ("baseline_renders.json" if args.release else "baseline.json")).write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
