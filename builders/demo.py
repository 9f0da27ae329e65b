"""``make demo``: build a small release and load it back with ``acciturn_data.load``.

The release comes from the fixture generator (``acciturn_data.testing.make_release``):
synthetic drawings with known rotations, real calibration against simulated predictions,
and real shards, index and manifest.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

import acciturn_data
from acciturn_data import so3
from acciturn_data.testing import make_release
from acciturn_data.verify import verify_release


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="demo-out")
    args = parser.parse_args()
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    print("demo: building the release with the fixture generator (acciturn_data.testing.make_release)")
    release = make_release(out / "release", videos=20, frames=24, image_size=96, shard_target_bytes=512 * 1024)
    problems = verify_release(release)
    print(f"demo: verify: {'OK' if not problems else problems}")
    ds = acciturn_data.load(split="train", max_cali_err=7, source=release)
    everything = acciturn_data.load(split="train", source=release)
    print(f"demo: load(split='train', max_cali_err=7): {len(ds)} of {len(everything)} train samples "
          f"from {len(ds.shards)} of {len(everything.shards)} shards")
    errs = []
    for sample in ds:
        # R_cali = R_sfm @ delta, and delta undoes the clip's SfM frame up to the canonical frame
        errs.append(so3.geodesic_deg(sample["R_cali"], sample["R_gt"]))
    print(f"demo: streamed {len(errs)} samples; R_cali vs ground truth: median {np.median(errs):.2f} deg")
    return 0 if not problems else 1


if __name__ == "__main__":
    raise SystemExit(main())
