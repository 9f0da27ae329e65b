"""What a release's bytes promise, checked on two fixture releases.

* **On one machine the bytes are a function of the inputs**: two writes in fresh processes
  (different hash seeds) give byte-identical files.
* **Across machines the content is the same**: member names and order, tar metadata, image and
  mask bytes, every JSON record in canonical form and every parquet row and schema agree with
  the recorded content in ``tests/data/release_content.json``; floats agree to ``FLOAT_TOL``.
  Checksums are *not* promised across machines: numpy's BLAS/LAPACK picks a kernel per CPU
  (e.g. AVX2 vs AVX-512), so the writer's projections and products can differ in the last bits,
  which changes a float's text, hence sizes, offsets and sha256s.

A refactor that changes a name, a layout, a pixel, a field or a value fails here. JPEG and
Parquet bytes depend on Pillow and pyarrow, so with other versions than the pinned ones the
content test is skipped, saying so. ``python tests/test_release_bytes.py --record`` rewrites
the recorded content after an intended format change.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import tarfile
from pathlib import Path
from typing import Any, Dict

import numpy
import PIL
import pyarrow
import pyarrow.parquet as pq
import pytest

from acciturn_data.atomic import canonical_json
from acciturn_data.testing import make_release

PINNED = {"pillow": "13.0.0", "pyarrow": "26.0.1", "numpy": "2.4.6"}
RELEASES = {
    "calibrated": dict(videos=6, frames=4, failed_videos=1, calibrated=True, masks=True, shard_target_bytes=16 * 1024),
    "uncalibrated": dict(videos=4, frames=3, calibrated=False, masks=False, categories=("car", "airplane")),
}
RECORDED = Path(__file__).parent / "data" / "release_content.json"
FLOAT_TOL = 1e-9
# Byte positions and checksums follow the length and digits of each float's text, so they are machine-dependent.
_POSITION = ("_offset", "_size", "_sha256", "_xxh3_128")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _tar_view(path: Path) -> list:
    members = []
    with tarfile.open(path) as tar:
        for m in tar.getmembers():
            data = tar.extractfile(m).read()
            meta = [m.name, m.type.decode(), m.mode, m.uid, m.gid, m.mtime, m.uname, m.gname]
            if m.name.endswith(".json"):
                record = json.loads(data)
                assert data == canonical_json(record), f"{path.name}:{m.name} is not canonical JSON"
                members.append(meta + [record])
            else:
                members.append(meta + [_sha256(data)])
    return members


def _parquet_view(path: Path) -> dict:
    meta = pq.ParquetFile(path).metadata
    table = pq.read_table(path)
    keep = [c for c in table.column_names if not c.endswith(_POSITION)]
    return {
        "schema": table.schema.to_string(show_schema_metadata=True),
        "row_groups": [meta.row_group(g).num_rows for g in range(meta.num_row_groups)],
        "codecs": sorted({meta.row_group(0).column(c).compression for c in range(meta.num_columns)}),
        "rows": table.select(keep).to_pylist(),
    }


def _manifest_view(path: Path) -> dict:
    manifest = json.loads(path.read_text())
    manifest["files"] = [{k: v for k, v in f.items() if k not in ("sha256", "size")} for f in manifest["files"]]
    return manifest


def content_view(release: Path) -> Dict[str, Any]:
    """Every file of ``release`` as machine-independent content (see the module docstring)."""
    view: Dict[str, Any] = {}
    for p in sorted(release.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(release).as_posix()
        if p.suffix == ".tar":
            view[rel] = _tar_view(p)
        elif p.suffix == ".parquet":
            view[rel] = _parquet_view(p)
        elif rel == "manifest.json":
            view[rel] = _manifest_view(p)
        else:
            view[rel] = _sha256(p.read_bytes())
    return view


def assert_same_content(got: Any, want: Any, where: str = "") -> None:
    """Equal, except that floats may differ by ``FLOAT_TOL``; names the first place that differs."""
    if isinstance(want, float) and isinstance(got, (float, int)) and not isinstance(got, bool):
        assert math.isclose(got, want, rel_tol=0, abs_tol=FLOAT_TOL) or (math.isnan(got) and math.isnan(want)), (
            f"{where}: {got!r} != {want!r}")
    elif isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), f"{where}: keys {sorted(got)} != {sorted(want)}"
        for k in want:
            assert_same_content(got[k], want[k], f"{where}/{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{where}: length {len(got)} != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same_content(g, w, f"{where}[{i}]")
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def _pinned_or_skip() -> None:
    versions = {"pillow": PIL.__version__, "pyarrow": pyarrow.__version__, "numpy": numpy.__version__}
    if versions != PINNED:
        pytest.skip(f"recorded with {PINNED}, running {versions}")


@pytest.mark.parametrize("name", sorted(RELEASES))
def test_release_content_is_unchanged(tmp_path, name):
    _pinned_or_skip()
    release = make_release(tmp_path / name, **RELEASES[name])
    recorded = json.loads(RECORDED.read_text())[name]
    assert_same_content(content_view(release), recorded, name)


_WRITE_AND_HASH = """
import hashlib, json, sys
from pathlib import Path
from acciturn_data.testing import make_release
rel = make_release(Path(sys.argv[1]), **json.loads(sys.argv[2]))
print(json.dumps({p.relative_to(rel).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                  for p in sorted(rel.rglob("*")) if p.is_file()}))
"""


def test_two_writes_in_fresh_processes_give_identical_bytes(tmp_path):
    hashes = []
    for seed in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=seed)
        out = subprocess.run([sys.executable, "-c", _WRITE_AND_HASH, str(tmp_path / seed),
                              json.dumps(RELEASES["calibrated"])], env=env, capture_output=True, text=True, check=True)
        hashes.append(json.loads(out.stdout))
    assert len(hashes[0]) >= 8 and hashes[0] == hashes[1]


def test_a_changed_value_or_pixel_is_caught(tmp_path):
    """The comparison is not vacuous: a float moved by 1e-6 and a changed image member both fail."""
    _pinned_or_skip()
    recorded = json.loads(RECORDED.read_text())["uncalibrated"]
    rows = recorded["index.parquet"]["rows"]
    moved = json.loads(json.dumps(recorded))
    moved["index.parquet"]["rows"][0]["R_sfm"][0][0] = rows[0]["R_sfm"][0][0] + 1e-6
    with pytest.raises(AssertionError, match=r"index.parquet/rows\[0\]/R_sfm\[0\]\[0\]"):
        assert_same_content(moved, recorded)
    image = moved["shards/train-000000.tar"][0]
    image[-1] = _sha256(b"other pixels")
    moved["index.parquet"]["rows"][0]["R_sfm"][0][0] = rows[0]["R_sfm"][0][0]
    with pytest.raises(AssertionError, match=r"train-000000.tar\[0\]"):
        assert_same_content(moved, recorded)


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        views = {n: content_view(make_release(Path(tmp) / n, **kw)) for n, kw in sorted(RELEASES.items())}
    RECORDED.parent.mkdir(exist_ok=True)
    RECORDED.write_text(json.dumps(views, indent=1, sort_keys=True) + "\n")
    print(f"recorded {RECORDED}")
