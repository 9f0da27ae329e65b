"""Start-up time of the ``acciturn`` command line, in one run: the wall-clock seconds of

* ``python -c pass`` (the interpreter alone: the baseline, measured in the same run),
* ``acciturn --help`` (every command registered, none run),
* ``acciturn info REL`` on a small fixture release (``acciturn_data.testing.make_release``),

each started as a new process ``--runs`` times (median, min and max reported; one unmeasured
warm-up run of each first, so the file-system cache is warm), plus the modules ``--help``
imports that are heavy (torch, the builders' per-clip pipeline, pycolmap, Ray, OpenCV). The
target is ``--help`` and ``info`` within 1 s each on an idle machine.

    python benchmarks/bench_cli_startup.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

from acciturn_data.testing import make_release

HEAVY = ("torch", "torchvision", "builders.pipeline", "builders.segment", "builders.qa", "pycolmap", "ray", "cv2",
         "matplotlib", "pybullet", "datasets")
TARGET_S = 1.0


def _cli() -> List[str]:
    """The installed ``acciturn`` script next to this interpreter, else ``python -m acciturn_data.cli``."""
    script = Path(sys.executable).with_name("acciturn")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "acciturn_data.cli"]


def _seconds(cmd: List[str], runs: int) -> Dict[str, float]:
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "runs": runs}


def help_imports() -> List[str]:
    """The :data:`HEAVY` modules that ``acciturn --help`` imports."""
    code = ("import contextlib, io, sys\nfrom acciturn_data.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n    try:\n        main(['--help'])\n"
            "    except SystemExit:\n        pass\n"
            f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return res.stdout.strip().splitlines()[-1].split() if res.stdout.strip() else []


def main(argv: "List[str] | None" = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=7, help="measured runs of each command (median reported)")
    parser.add_argument("--out", default=None, metavar="DIR", help="write cli_startup.json there")
    args = parser.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench-cli-"))
    try:
        rel = make_release(tmp / "release", videos=6, frames=8, seed=0)
        cli = _cli()
        env_note = {"cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}
        result = {
            "python -c pass": _seconds([sys.executable, "-c", "pass"], args.runs),
            "acciturn --help": _seconds(cli + ["--help"], args.runs),
            "acciturn info REL": _seconds(cli + ["info", str(rel)], args.runs),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = result["python -c pass"]["median_s"]
    print(f"machine: {env_note['cpus']} CPUs, 1-min load average {env_note['load_avg_1min']:.2f} at the start")
    print(f"{'command':<22}{'median':>9}{'min':>8}{'max':>8}{'minus python':>14}")
    for name, r in result.items():
        print(f"{name:<22}{r['median_s']:>8.3f}s{r['min_s']:>7.3f}s{r['max_s']:>7.3f}s{r['median_s'] - base:>13.3f}s")
    heavy = help_imports()
    print(f"heavy modules imported by --help: {', '.join(heavy) or 'none'}")
    ok = all(result[k]["median_s"] <= TARGET_S for k in ("acciturn --help", "acciturn info REL"))
    print(f"target (median <= {TARGET_S:.0f} s, idle machine): {'met' if ok else 'NOT met'}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "cli_startup.json").write_text(json.dumps({"results": result, "machine": env_note, "help_imports": heavy,
                                                          "target_s": TARGET_S}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
