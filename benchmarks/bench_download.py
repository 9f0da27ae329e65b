"""Download throughput from a local HTTP server: acciturn_data's fetcher (hashing while it
downloads, atomic move into the cache) against plain ``curl -o`` of the same files, measured
in the same run, best of --repeats.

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
from pathlib import Path

from acciturn_data.remote import fetch_urls


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--files", type=int, default=4)
    parser.add_argument("--mib", type=int, default=64, help="size of each file")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # Outputs go to a RAM disk where there is one, so that page-cache writeback (which varies by
    # a factor of 10 between runs on this machine) does not swamp the comparison.
    shm = "/dev/shm" if Path("/dev/shm").is_dir() else None
    with tempfile.TemporaryDirectory(dir=shm) as tmp:
        root = Path(tmp) / "served"
        root.mkdir()
        files = []
        for k in range(args.files):
            data = os.urandom(args.mib << 20)
            (root / f"shard-{k}.tar").write_bytes(data)
            files.append((f"shard-{k}.tar", hashlib.sha256(data).hexdigest(), len(data)))
        total = sum(f[2] for f in files)
        best = {"curl": 0.0, "acciturn": 0.0}
        # the server runs in its own process so that it does not share a GIL with the client
        server = subprocess.Popen([sys.executable, "-m", "acciturn_data.testing_http", str(root)], stdout=subprocess.PIPE, text=True)
        url = server.stdout.readline().strip()
        try:
            for r in range(args.repeats):
                dest = Path(tmp) / f"curl-{r}"
                dest.mkdir()
                t = time.perf_counter()
                for name, _, _ in files:
                    subprocess.run(["curl", "-sf", "-o", str(dest / name), f"{url}/{name}"], check=True)
                best["curl"] = max(best["curl"], total / (time.perf_counter() - t))
                shutil.rmtree(dest)
                os.environ["ACCITURN_CACHE"] = str(Path(tmp) / f"cache-{r}")
                t = time.perf_counter()
                for name, sha, size in files:
                    fetch_urls([f"{url}/{name}"], sha, size, name=name, progress=False)
                best["acciturn"] = max(best["acciturn"], total / (time.perf_counter() - t))
                shutil.rmtree(Path(tmp) / f"cache-{r}")
        finally:
            server.kill()
    result = {"output_dir": shm or tempfile.gettempdir(), "files": args.files, "mib_each": args.mib, "curl_MiB_s": best["curl"] / 2**20,
              "acciturn_MiB_s": best["acciturn"] / 2**20, "ratio": best["acciturn"] / best["curl"]}
    (out / "download.json").write_text(json.dumps(result, indent=2))
    text = (f"{args.files} files x {args.mib} MiB from 127.0.0.1 into {result['output_dir']}: curl {result['curl_MiB_s']:.0f} MiB/s, "
            f"acciturn_data {result['acciturn_MiB_s']:.0f} MiB/s (sha256 while downloading): ratio {result['ratio']:.2f}")
    (out / "download.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
