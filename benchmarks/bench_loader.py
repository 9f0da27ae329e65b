"""Loader throughput and bytes read, as ratios against baselines measured in the same run.

Throughput (decoded samples per second, best of --repeats, single process and a 2-worker
torch DataLoader) of acciturn_data streaming and map-style loading against
  (a) the ceiling: Pillow decoding the same JPEG bytes from memory in a tight loop, and
  (b) Hugging Face ``datasets`` streaming the same shards (``load_dataset("webdataset")``).
Bytes read (``rchar`` of /proc/self/io, everything from opening the release to the last
sample) for ``max_cali_err=7`` against the bytes of the qualifying samples' members.

    python benchmarks/bench_loader.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import io
import json
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, Iterable

import numpy as np
from PIL import Image

import acciturn_data
from acciturn_data.testing import make_release


def best_rates(runs: Dict[str, Callable[[], int]], repeats: int) -> Dict[str, float]:
    """Best samples/s of each run over ``repeats`` rounds; rounds interleave the runs so that
    machine load drifts affect all of them alike. Also, under ``<name>_ratio``, the median over
    rounds of each run's rate divided by the first run's (the ceiling's) rate *in the same round*:
    a ratio of neighbours in time, which drifts of the machine's speed between rounds (a shared
    virtual machine) do not bias the way a ratio of two bests can be."""
    best = {name: 0.0 for name in runs}
    ratios: Dict[str, list] = {name: [] for name in runs}
    for _ in range(repeats):
        rates = {}
        for name, run in runs.items():
            t = time.perf_counter()
            n = run()
            rates[name] = n / (time.perf_counter() - t)
            best[name] = max(best[name], rates[name])
        first = next(iter(runs))
        for name in runs:
            ratios[name].append(rates[name] / rates[first])
    return {**best, **{f"{name}_ratio": float(np.median(r)) for name, r in ratios.items()}}


def rchar() -> int:
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise RuntimeError("no rchar in /proc/self/io")


def _size(sample: Dict) -> tuple:
    return sample["image"].size


class _JpegBytes:
    """Map-style dataset of in-memory JPEG bytes (the multi-worker ceiling)."""

    def __init__(self, blobs):
        self.blobs = blobs

    def __len__(self):
        return len(self.blobs)

    def __getitem__(self, i):
        im = Image.open(io.BytesIO(self.blobs[i]))
        im.load()
        return im.size


def _hf_stream(shards):
    import datasets

    return datasets.load_dataset("webdataset", data_files={"train": shards}, split="train", streaming=True)


def _count(it: Iterable) -> int:
    return sum(1 for _ in it)


def throughput(root: Path, repeats: int) -> Dict[str, float]:
    from torch.utils.data import DataLoader

    ds = acciturn_data.load(split=None, source=root, transform=_size)
    blobs = [ds.raw(i)["jpg"] for i in range(len(ds))]
    shards = sorted(str(p) for p in (root / "shards").glob("*.tar"))

    def ceiling() -> int:
        for b in blobs:
            im = Image.open(io.BytesIO(b))
            im.load()
        return len(blobs)

    def hf() -> int:
        n = 0
        for sample in _hf_stream(shards):
            sample["jpg"].load()
            n += 1
        return n

    def loader(dataset, **kw) -> Callable[[], int]:
        return lambda: sum(len(b) for b in DataLoader(dataset, batch_size=32, num_workers=2, collate_fn=list, **kw))

    hf_ds = _hf_stream(shards).map(lambda s: {"size": list(s["jpg"].size)}, remove_columns=["jpg", "json", "mask.png"])
    cold = acciturn_data.load(split=None, source=root, transform=_size)
    r = best_rates({"stream_1p_first_pass": lambda: _count(cold), "ceiling_1p_first": ceiling}, 1)
    r.update(best_rates({
        "ceiling_1p": ceiling,
        "stream_1p": lambda: _count(ds),
        "map_1p": lambda: _count(ds[i] for i in range(len(ds))),
    }, repeats))
    r.update(best_rates({"ceiling_1p_hf": ceiling, "hf_1p": hf}, repeats))
    r.update(best_rates({
        "ceiling_2w": loader(_JpegBytes(blobs)),
        "stream_2w": loader(ds.stream()),
        "map_2w": loader(ds),
    }, repeats))
    r.update(best_rates({"ceiling_2w_hf": loader(_JpegBytes(blobs)), "hf_2w": loader(hf_ds)}, repeats))
    r["samples"] = len(ds)
    r["mean_jpeg_bytes"] = float(np.mean([len(b) for b in blobs]))
    return r


def bytes_read(root: Path, max_cali_err: float = 7.0) -> Dict[str, float]:
    before = rchar()
    ds = acciturn_data.load(split=None, max_cali_err=max_cali_err, source=root)
    n = _count(ds)
    read = rchar() - before
    rows = ds.rows.to_pylist()
    qualifying = sum(r["jpg_size"] + r["json_size"] + (r["mask_size"] or 0) for r in rows)
    spans = sum(r["sample_size"] for r in rows)
    videos = acciturn_data.open_release(root).videos.to_pylist()
    ok = [v for v in videos if v["status"] == "ok"]
    share = sum(1 for v in ok if v["cali_err_deg"] <= max_cali_err) / len(ok)
    return {"samples": n, "videos_qualifying_share": share, "bytes_read": read, "qualifying_bytes": qualifying,
            "ratio": read / qualifying, "span_bytes": spans, "ratio_to_spans": read / spans}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--videos", type=int, default=20)
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = make_release(Path(tmp) / "throughput", videos=args.videos, frames=args.frames, image_size=224,
                            textured=True, splits=["train"] * args.videos, shard_target_bytes=4 << 20)
        tp = throughput(root, args.repeats)
        # 50 clips with noise rising to 70°: about 10% of clips calibrate within 7°
        sel_root = make_release(Path(tmp) / "selective", videos=50, frames=40, image_size=224, textured=True,
                                splits=["train"] * 50, max_noise_deg=70.0, shard_target_bytes=2 << 20, seed=1)
        br = bytes_read(sel_root)
    result = {"throughput_samples_per_s": tp, "bytes_read_max_cali_err_7": br}
    (out / "loader.json").write_text(json.dumps(result, indent=2))
    lines = [
        f"samples: {tp['samples']}, mean JPEG {tp['mean_jpeg_bytes'] / 1024:.1f} KiB (224x224)",
        "| reader | 1 process (samples/s) | ratio to ceiling: of bests, median per round | 2 workers (samples/s) | "
        "ratio to ceiling: of bests, median per round |",
        "|---|---|---|---|---|",
    ]
    for name, key in [("Pillow decode loop (ceiling)", "ceiling"), ("acciturn_data streaming", "stream"),
                      ("acciturn_data map-style", "map"), ("HF datasets streaming", "hf")]:
        a, b = tp[f"{key}_1p"], tp[f"{key}_2w"]
        ra, rb = tp[f"{key}_1p_ratio"], tp[f"{key}_2w_ratio"]
        lines.append(f"| {name} | {a:.0f} | {a / tp['ceiling_1p']:.2f}, {ra:.2f} | {b:.0f} | {b / tp['ceiling_2w']:.2f}, {rb:.2f} |")
    lines.append(f"| acciturn_data streaming, first pass (records schema-checked) | {tp['stream_1p_first_pass']:.0f} | "
                 f"{tp['stream_1p_first_pass'] / tp['ceiling_1p_first']:.2f} (to a ceiling pass run next to it) | | |")
    lines.append("")
    lines.append(f"max_cali_err=7: {br['videos_qualifying_share']:.0%} of clips qualify, {br['samples']} samples; "
                 f"bytes read {br['bytes_read']} vs qualifying member bytes {br['qualifying_bytes']}: ratio {br['ratio']:.3f} "
                 f"(vs the samples' tar spans {br['span_bytes']}: {br['ratio_to_spans']:.3f})")
    text = "\n".join(lines)
    (out / "loader.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
