"""Downloading filtered subsets from a local HTTP server (in its own process), in one run:
for selections of 1%, 10%, 50% and 100% of a release's clips (drawn with a fixed seed), the
shard bytes transferred and the seconds taken by

* ``download(...)`` with ranged fetches of the selected samples (the default),
* ``download(..., whole_shards=True)`` (every shard that holds a selected sample, whole),
* one ``curl`` process fetching those same whole shards (no hashing, no verification),

each into a fresh cache on a RAM disk where there is one; ranged fetches for each
``--gaps`` value (``ACCITURN_RANGE_GAP``: default 1 MiB, and 64 KiB). ``--throughput`` adds the raw
fetcher-vs-curl throughput on large random files.

    python benchmarks/bench_download.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from acciturn_data import open_release
from acciturn_data.downloads import download
from acciturn_data.remote import fetch_urls
from acciturn_data.testing import make_release

HTTP_SERVER = Path(__file__).resolve().parents[1] / "tests" / "http_server.py"  # the tests' real HTTP server, run as a script


def _served(url: str) -> dict:
    with urllib.request.urlopen(f"{url}/_stats") as r:
        return json.loads(r.read())


def _tar_bytes(before: dict, after: dict) -> int:
    return sum(n - before.get(p, 0) for p, n in after.items() if p.endswith(".tar"))


def _server(root: Path):
    proc = subprocess.Popen([sys.executable, str(HTTP_SERVER), str(root)], stdout=subprocess.PIPE, text=True)
    return proc, proc.stdout.readline().strip()


def selections(args: argparse.Namespace, tmp: Path) -> dict:
    root = make_release(tmp / "release", videos=args.clips, frames=args.frames, seed=5, image_size=args.image_size,
                        textured=True, splits=["train"] * args.clips, shard_target_bytes=args.shard_mib << 20)
    release = open_release(root)
    sizes = {e["path"]: e["size"] for e in release.manifest["files"]}
    clips = sorted(set(release.index["video_id"].to_pylist()))
    rng = np.random.default_rng(0)
    proc, url = _server(root)
    rows_out = []
    try:
        for pct in args.percents:
            n = max(1, round(len(clips) * pct / 100))
            vids = sorted(rng.choice(clips, size=n, replace=False).tolist())
            rows = release.select(split=None, video_ids=vids)
            shards = sorted(set(rows["shard"].to_pylist()))
            row = {"percent": pct, "clips": n, "samples": rows.num_rows, "shards": len(shards),
                   "selected_bytes": int(sum(rows["sample_size"].to_pylist())),
                   "shard_bytes": int(sum(sizes[s] for s in shards))}
            modes = [(f"ranged_gap{g}", False, g) for g in args.gaps] + [("whole", True, args.gaps[0])]
            for mode, whole, gap in modes:
                os.environ["ACCITURN_RANGE_GAP"] = str(gap)
                os.environ["ACCITURN_CACHE"] = str(tmp / f"cache-{mode}-{pct}")
                before = _served(url)
                t = time.perf_counter()
                download(url, split=None, video_ids=vids, dest=tmp / f"dl-{mode}-{pct}", whole_shards=whole)
                row[f"{mode}_s"] = time.perf_counter() - t
                row[f"{mode}_bytes"] = _tar_bytes(before, _served(url))
                shutil.rmtree(tmp / f"cache-{mode}-{pct}")
                shutil.rmtree(tmp / f"dl-{mode}-{pct}")
            dest = tmp / f"curl-{pct}"
            dest.mkdir()
            cmd = ["curl", "-sf"]
            for s in shards:
                cmd += [f"{url}/{s}", "-o", str(dest / Path(s).name)]
            before = _served(url)
            t = time.perf_counter()
            subprocess.run(cmd, check=True)
            row["curl_s"] = time.perf_counter() - t
            row["curl_bytes"] = _tar_bytes(before, _served(url))
            shutil.rmtree(dest)
            rows_out.append(row)
    finally:
        proc.kill()
    total = sum(sizes[p] for p in sizes if p.endswith(".tar"))
    return {"release": {"clips": args.clips, "frames": args.frames, "image_size": args.image_size,
                        "shard_mib": args.shard_mib, "shard_bytes_total": total,
                        "sample_bytes_mean": float(np.mean(release.index["sample_size"].to_pylist()))},
            "range_gaps": args.gaps, "rows": rows_out}


def throughput(args: argparse.Namespace, tmp: Path) -> dict:
    root = tmp / "served"
    root.mkdir()
    files = []
    for k in range(args.files):
        data = os.urandom(args.mib << 20)
        (root / f"shard-{k}.tar").write_bytes(data)
        files.append((f"shard-{k}.tar", hashlib.sha256(data).hexdigest(), len(data)))
    total = sum(f[2] for f in files)
    best = {"curl": 0.0, "acciturn": 0.0}
    proc, url = _server(root)
    try:
        for r in range(args.repeats):
            dest = tmp / f"curl-{r}"
            dest.mkdir()
            t = time.perf_counter()
            for name, _, _ in files:
                subprocess.run(["curl", "-sf", "-o", str(dest / name), f"{url}/{name}"], check=True)
            best["curl"] = max(best["curl"], total / (time.perf_counter() - t))
            shutil.rmtree(dest)
            os.environ["ACCITURN_CACHE"] = str(tmp / f"cache-{r}")
            t = time.perf_counter()
            for name, sha, size in files:
                fetch_urls([f"{url}/{name}"], sha, size, name=name, progress=False)
            best["acciturn"] = max(best["acciturn"], total / (time.perf_counter() - t))
            shutil.rmtree(tmp / f"cache-{r}")
    finally:
        proc.kill()
    return {"files": args.files, "mib_each": args.mib, "curl_MiB_s": best["curl"] / 2**20,
            "acciturn_MiB_s": best["acciturn"] / 2**20, "ratio": best["acciturn"] / best["curl"]}


def _kib(n: int) -> str:
    return f"{n >> 20} MiB" if n >= 1 << 20 and n % (1 << 20) == 0 else f"{n >> 10} KiB"


def _table(result: dict) -> str:
    mb = 1e6
    gaps = result["range_gaps"]
    head = ["clips selected", "samples", "selected MB"] + [f"ranged, gap {_kib(g)}: MB (× selected), s" for g in gaps] \
        + ["whole shards: MB (×), s", "curl whole shards: MB, s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result["rows"]:
        sel = r["selected_bytes"]
        cells = [f"{r['percent']:g}% ({r['clips']})", str(r["samples"]), f"{sel / mb:.2f}"]
        for mode in [f"ranged_gap{g}" for g in gaps] + ["whole"]:
            cells.append(f"{r[mode + '_bytes'] / mb:.2f} ({r[mode + '_bytes'] / sel:.2f}), {r[mode + '_s']:.2f}")
        cells.append(f"{r['curl_bytes'] / mb:.2f}, {r['curl_s']:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--clips", type=int, default=100)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--shard-mib", type=int, default=4)
    parser.add_argument("--percents", type=float, nargs="*", default=[1, 10, 50, 100])
    parser.add_argument("--gaps", type=int, nargs="+", default=[1 << 20, 64 << 10],
                        help="ACCITURN_RANGE_GAP values to measure (the first also for whole shards)")
    parser.add_argument("--throughput", action="store_true", help="also measure raw throughput against curl")
    parser.add_argument("--files", type=int, default=4)
    parser.add_argument("--mib", type=int, default=32, help="size of each file (--throughput)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # Outputs go to a RAM disk where there is one, so that page-cache writeback (which varies by
    # a factor of 10 between runs on this machine) does not swamp the comparison.
    shm = "/dev/shm" if Path("/dev/shm").is_dir() else None
    with tempfile.TemporaryDirectory(dir=shm) as tmp:
        result = {"output_dir": shm or tempfile.gettempdir(), "selections": selections(args, Path(tmp))}
        if args.throughput:
            result["throughput"] = throughput(args, Path(tmp))
    (out / "download.json").write_text(json.dumps(result, indent=2))
    text = _table(result["selections"])
    if "throughput" in result:
        t = result["throughput"]
        text += (f"\n\n{t['files']} files x {t['mib_each']} MiB: curl {t['curl_MiB_s']:.0f} MiB/s, acciturn_data "
                 f"{t['acciturn_MiB_s']:.0f} MiB/s (sha256 while downloading): ratio {t['ratio']:.2f}")
    (out / "download.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
