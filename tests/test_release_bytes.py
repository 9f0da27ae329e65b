"""The bytes of a release do not depend on how the library is arranged inside.

The sha256 of every file of two fixture releases, as written by the library before the reader,
writer and output-path code were split into their modules (commit ad0d1f7) with the pinned
versions in constraints.txt. A refactor that changes a single byte of a shard, a table or the
manifest fails here. JPEG and Parquet bytes depend on Pillow and pyarrow, so with other versions
than the pinned ones the test is skipped, saying so.
"""

import hashlib

import numpy
import PIL
import pyarrow
import pytest

from acciturn_data.testing import make_release

PINNED = {"pillow": "13.0.0", "pyarrow": "26.0.1", "numpy": "2.4.6"}
RELEASES = {
    "calibrated": dict(videos=6, frames=4, failed_videos=1, calibrated=True, masks=True, shard_target_bytes=16 * 1024),
    "uncalibrated": dict(videos=4, frames=3, calibrated=False, masks=False, categories=("car", "airplane")),
}
SHA256 = {
    "calibrated": {
        "index.parquet": "f12f8a1075425b4e1e723708a39e398caa95363787a9d48a1db4822b16c3be68",
        "manifest.json": "c3d7c416d8ab63244b4c35819c8538b8160bfbf8da9f12a82027b0042e9edc97",
        "shards/test-000000.tar": "8952b97922c5481da92fe4f725e44c473edc2ad9637ecf28b50cce27ada8b787",
        "shards/train-000000.tar": "0d0071de705e24b9847d14325fa021048e282bb8457e3b4582b05c507813ea80",
        "shards/train-000001.tar": "4794e8df342a75d71ef43400a4b8679dc4a50b0afbf9a13dad1965157b4f9913",
        "shards/train-000002.tar": "1d506616524b8070fa1c76c8cdb8657f40978eed6c12377a97e276c51f0c39c7",
        "shards/train-000003.tar": "507eaab23df06a47a301da16c4a917a36669cf654e0147350ac3304186cb1e34",
        "shards/val-000000.tar": "2b7dd3440f537dc259eda39ee02c617def5b0d5e645d6a9130d41b85be3c7373",
        "videos.parquet": "26561e63c7f2654cea3bb1f648742fa72924c9967968bb5e575b21cc5913ff52"
    },
    "uncalibrated": {
        "index.parquet": "b5331a4a943e50e47c9fe205ae51b7b5adbf89c61dd4fe78fc71b8cd6d8d3a57",
        "manifest.json": "9d6670e4e982b1853789b77cc024978ed3630f2748712bed4d915ee0313996f3",
        "shards/train-000000.tar": "1f2abd71ba60520419515f4fc7c23ef193d21e27daf360ce6d1c756cb9868aaf",
        "shards/val-000000.tar": "29dfce3ce05f1a8737a54068c421db931f9661457fcfc58f227cf2cb2bab5c70",
        "videos.parquet": "7f6c2031ec17954ca868c0448f7e812de72d2b8808ca4ec1299afd9bc6d7f9a7"
    }
}


@pytest.mark.parametrize("name", sorted(RELEASES))
def test_release_bytes_are_unchanged(tmp_path, name):
    versions = {"pillow": PIL.__version__, "pyarrow": pyarrow.__version__, "numpy": numpy.__version__}
    if versions != PINNED:
        pytest.skip(f"recorded with {PINNED}, running {versions}")
    release = make_release(tmp_path / name, **RELEASES[name])
    files = {p.relative_to(release).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
             for p in sorted(release.rglob("*")) if p.is_file()}
    assert sorted(files) == sorted(SHA256[name])
    changed = [rel for rel in files if files[rel] != SHA256[name][rel]]
    assert not changed, f"bytes changed in {changed}"
