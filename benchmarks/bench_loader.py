"""Loader throughput and bytes read, as ratios against baselines measured in the same run.

Throughput (decoded samples per second, single process and a 2-worker torch DataLoader) of
acciturn_data streaming and map-style loading against
  (a) the ceiling: Pillow decoding the same JPEG bytes from memory in a tight loop, and
  (b) Hugging Face ``datasets`` streaming the same shards (``load_dataset("webdataset")``).
Every reader runs once per round, rounds interleaved, so each ratio is also taken between
neighbours in time. Single-process ratios to the ceiling are also measured *paired per
shard* (about 140 samples, some 60 ms): the ceiling over a shard's JPEGs and the reader over
the same shard's samples, right after each other, in alternating order; a round's ratio is the
ceiling's time over the reader's, summed over shards (a second estimate, on chunks whose JPEGs
fit the CPU caches, where the whole-release rounds do not). Every acciturn_data read is checked: against ``sample_xxh3_128`` in the
release written by this library, and against ``sample_sha256`` in the same release with that
column removed (what a release written before schema 1.3.0 holds), measured next to it.
The loader decodes a crop whose JPEG frame header declares its record's size with Pillow's JPEG
decoder straight into an image of that size, skipping ``Image.open``'s header parse; that decode
alone, in a loop over the same bytes (``Image.frombytes(..., "jpeg")``), is measured as a second
reference, the ceiling of the loader's own way of decoding.
Single-process streaming reads ahead on a helper thread (``read_ahead``, the default with two
CPUs or more); the same streaming read inline (``read_ahead=False``) is measured next to it.
DataLoader workers read inline (the default there).
Bytes read (``rchar`` of /proc/self/io, everything from opening the release to the last
sample) for ``max_cali_err=7`` against the bytes of the qualifying samples' members.

    python benchmarks/bench_loader.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, Iterable, List

import numpy as np
import pyarrow.parquet as pq
from PIL import Image

import acciturn_data
from acciturn_data.format import INDEX, MANIFEST, SAMPLE_XXH3_128
from acciturn_data.hashing import sha256_file
from acciturn_data.testing import make_release


def rounds(runs: Dict[str, Callable[[], int]], repeats: int) -> Dict[str, List[float]]:
    """Samples/s of each run in each of ``repeats`` rounds; a round runs every run once, in
    order, so that drifts of the machine's speed (a shared virtual machine) affect neighbours
    alike."""
    rates: Dict[str, List[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            t = time.perf_counter()
            n = run()
            rates[name].append(n / (time.perf_counter() - t))
    return rates


def summary(rates: Dict[str, List[float]], ceiling: str, suffix: str) -> Dict[str, float]:
    """Per run (named ``<run><suffix>``): the best rate; ``_ratio``, the median over rounds of
    its rate over the ceiling's in the same round; ``_ratio_min``, the lowest of those;
    ``_ratio_of_bests``, best over best."""
    out: Dict[str, float] = {}
    top = max(rates[ceiling])
    for name, values in rates.items():
        per_round = np.asarray(values) / np.asarray(rates[ceiling])
        out[f"{name}{suffix}"] = max(values)
        out[f"{name}{suffix}_ratio"] = float(np.median(per_round))
        out[f"{name}{suffix}_ratio_min"] = float(per_round.min())
        out[f"{name}{suffix}_ratio_of_bests"] = max(values) / top
    return out


def paired(pairs: Dict[str, List[tuple]], repeats: int) -> Dict[str, List[float]]:
    """Per reader, per round: the ceiling's time over the reader's, both summed over chunks,
    where each chunk is a ``(ceiling, reader)`` pair of calls run right after each other
    (which goes first alternates), so both see the same moment of a drifting machine."""
    out: Dict[str, List[float]] = {name: [] for name in pairs}
    for r in range(repeats):
        for name, chunks in pairs.items():
            spent = [0.0, 0.0]
            for k, (ceiling, reader) in enumerate(chunks):
                order = ((0, ceiling), (1, reader)) if (r + k) % 2 == 0 else ((1, reader), (0, ceiling))
                for slot, run in order:
                    t = time.perf_counter()
                    run()
                    spent[slot] += time.perf_counter() - t
            out[name].append(spent[0] / spent[1])
    return out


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


def without_fast_checksums(root: Path, out: Path) -> Path:
    """A copy of the release at ``root`` whose index lacks ``sample_xxh3_128`` (as one written
    before schema 1.3.0), its manifest entry for the index updated."""
    shutil.copytree(root, out)
    table = pq.read_table(out / INDEX)
    pq.write_table(table.drop_columns([SAMPLE_XXH3_128]), out / INDEX)
    manifest = json.loads((out / MANIFEST).read_text())
    for entry in manifest["files"]:
        if entry["path"] == INDEX:
            entry["size"], entry["sha256"] = (out / INDEX).stat().st_size, sha256_file(out / INDEX)
    (out / MANIFEST).write_text(json.dumps(manifest))
    return out


def throughput(root: Path, old_root: Path, repeats: int) -> Dict[str, float]:
    from torch.utils.data import DataLoader

    ds = acciturn_data.load(split=None, source=root, transform=_size)
    old = acciturn_data.load(split=None, source=old_root, transform=_size)
    inline = acciturn_data.load(split=None, source=root, transform=_size, read_ahead=False)
    assert ds.rows[SAMPLE_XXH3_128].null_count == 0 and SAMPLE_XXH3_128 not in old.rows.column_names
    blobs = [ds.raw(i)["jpg"] for i in range(len(ds))]
    shards = sorted(str(p) for p in (root / "shards").glob("*.tar"))

    def ceiling() -> int:
        for b in blobs:
            im = Image.open(io.BytesIO(b))
            im.load()
        return len(blobs)

    sizes = [Image.open(io.BytesIO(b)).size for b in blobs]

    def decoder() -> int:
        for b, size in zip(blobs, sizes):
            Image.frombytes("RGB", size, b, "jpeg", "RGB", "")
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
    r = summary(rounds({"ceiling": ceiling, "stream_first_pass": lambda: _count(cold)}, 1), "ceiling", "_first")
    _count(ds), _count(old), _count(inline)  # the rounds measure later passes: records checked once per process
    one = rounds({
        "ceiling": ceiling,
        "decoder": decoder,
        "stream": lambda: _count(ds),
        "stream_inline": lambda: _count(inline),
        "map": lambda: _count(ds[i] for i in range(len(ds))),
        "stream_sha256": lambda: _count(old),
        "hf": hf,
    }, repeats)
    two = rounds({
        "ceiling": loader(_JpegBytes(blobs)),
        "stream": loader(ds.stream()),
        "map": loader(ds),
        "hf": loader(hf_ds),
    }, repeats)
    by_shard = {}
    for shard in ds.shards:
        part, part_old = ds.filter(shard=shard), old.filter(shard=shard)
        jpegs = [blobs[ds.position(k)] for k in part.keys]
        _count(part), _count(part_old), [part[i] for i in range(len(part))]  # records parsed before timing
        by_shard[shard] = (jpegs, part, part_old)

    def decode(jpegs) -> Callable[[], int]:
        def run() -> int:
            for b in jpegs:
                im = Image.open(io.BytesIO(b))
                im.load()
            return len(jpegs)
        return run

    pairs = {
        "stream": [(decode(j), (lambda p=p: _count(p))) for j, p, _ in by_shard.values()],
        "map": [(decode(j), (lambda p=p: _count(p[i] for i in range(len(p))))) for j, p, _ in by_shard.values()],
        "stream_sha256": [(decode(j), (lambda q=q: _count(q))) for j, _, q in by_shard.values()],
    }
    for name, ratios in paired(pairs, repeats).items():
        r[f"{name}_1p_paired"], r[f"{name}_1p_paired_min"] = float(np.median(ratios)), float(min(ratios))
    r["shards"] = len(by_shard)
    r.update(summary(one, "ceiling", "_1p"))
    r.update(summary(two, "ceiling", "_2w"))
    for name in ("stream", "stream_inline"):
        own = np.asarray(one[name]) / np.asarray(one["decoder"])
        r[f"{name}_over_decoder_1p_min"], r[f"{name}_over_decoder_1p_median"] = float(own.min()), float(np.median(own))
    for key, rates in (("1p", one), ("2w", two)):
        lead = np.asarray(rates["stream"]) / np.asarray(rates["hf"])
        r[f"stream_over_hf_{key}_min"], r[f"stream_over_hf_{key}_median"] = float(lead.min()), float(np.median(lead))
    r["samples"] = len(ds)
    r["repeats"] = repeats
    r["mean_jpeg_bytes"] = float(np.mean([len(b) for b in blobs]))
    r["mean_span_bytes"] = float(np.mean(ds.rows["sample_size"].to_numpy()))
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
        old_root = without_fast_checksums(root, Path(tmp) / "throughput-sha256")
        tp = throughput(root, old_root, args.repeats)
        # 50 clips with noise rising to 70°: about 10% of clips calibrate within 7°
        sel_root = make_release(Path(tmp) / "selective", videos=50, frames=40, image_size=224, textured=True,
                                splits=["train"] * 50, max_noise_deg=70.0, shard_target_bytes=2 << 20, seed=1)
        br = bytes_read(sel_root)
    result = {"throughput_samples_per_s": tp, "bytes_read_max_cali_err_7": br}
    (out / "loader.json").write_text(json.dumps(result, indent=2))
    lines = [
        f"samples: {tp['samples']}, mean JPEG {tp['mean_jpeg_bytes'] / 1024:.1f} KiB, mean span "
        f"{tp['mean_span_bytes'] / 1000:.1f} KB (224x224), {tp['repeats']} rounds",
        "| reader | 1 process (samples/s) | ratio to ceiling: median per round, lowest round, of bests | "
        "2 workers (samples/s) | ratio to ceiling: median per round, lowest round, of bests |",
        "|---|---|---|---|---|",
    ]
    for name, key in [("Pillow decode loop (ceiling)", "ceiling"),
                      ("Pillow's JPEG decoder alone, at the record's size (the loader's decode)", "decoder"),
                      ("acciturn_data streaming (xxh3-128 per read; read ahead in 1 process)", "stream"),
                      ("acciturn_data streaming, read inline (read_ahead=False)", "stream_inline"),
                      ("acciturn_data map-style (xxh3-128 per read)", "map"),
                      ("acciturn_data streaming, release without xxh3 (sha256 per read)", "stream_sha256"),
                      ("HF datasets streaming", "hf")]:
        cells = []
        for run in ("1p", "2w"):
            if f"{key}_{run}" not in tp:
                cells += ["", ""]
                continue
            cells += [f"{tp[f'{key}_{run}']:.0f}", f"{tp[f'{key}_{run}_ratio']:.3f}, {tp[f'{key}_{run}_ratio_min']:.3f}, "
                      f"{tp[f'{key}_{run}_ratio_of_bests']:.3f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append(f"| acciturn_data streaming, first pass (records schema-checked) | {tp['stream_first_pass_first']:.0f} | "
                 f"{tp['stream_first_pass_first_ratio']:.3f} (to a ceiling pass run next to it) | | |")
    lines.append("")
    lines.append(f"paired per shard ({tp['shards']} shards), single process, ratio to the ceiling: median over rounds, "
                 f"lowest round: " + "; ".join(f"{label} {tp[f'{key}_1p_paired']:.3f}, {tp[f'{key}_1p_paired_min']:.3f}"
                                               for label, key in (("streaming", "stream"), ("map-style", "map"),
                                                                  ("streaming, sha256 per read", "stream_sha256"))))
    lines.append(f"streaming over the loader's own decode loop, median per round, lowest round: 1 process "
                 f"{tp['stream_over_decoder_1p_median']:.3f}, {tp['stream_over_decoder_1p_min']:.3f}; read inline "
                 f"{tp['stream_inline_over_decoder_1p_median']:.3f}, {tp['stream_inline_over_decoder_1p_min']:.3f}")
    lines.append(f"acciturn streaming over HF datasets streaming, per round: 1 process lowest {tp['stream_over_hf_1p_min']:.2f}x "
                 f"(median {tp['stream_over_hf_1p_median']:.2f}x); 2 workers lowest {tp['stream_over_hf_2w_min']:.2f}x "
                 f"(median {tp['stream_over_hf_2w_median']:.2f}x)")
    lines.append(f"max_cali_err=7: {br['videos_qualifying_share']:.0%} of clips qualify, {br['samples']} samples; "
                 f"bytes read {br['bytes_read']} vs qualifying member bytes {br['qualifying_bytes']}: ratio {br['ratio']:.3f} "
                 f"(vs the samples' tar spans {br['span_bytes']}: {br['ratio_to_spans']:.3f})")
    text = "\n".join(lines)
    (out / "loader.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
