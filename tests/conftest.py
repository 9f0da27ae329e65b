import hashlib
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from acciturn_data.hashing import xxh3_128_bytes
from acciturn_data.testing import make_release

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


@pytest.fixture(scope="session")
def release(tmp_path_factory):
    """A calibrated fixture release, shared read-only by tests that do not modify it."""
    return make_release(tmp_path_factory.mktemp("rel") / "release", videos=10, frames=12, seed=3, failed_videos=1)


@pytest.fixture
def fresh_release(tmp_path):
    """A private copy to tamper with."""
    return make_release(tmp_path / "release", videos=6, frames=8, seed=5)


@pytest.fixture
def env(tmp_path, monkeypatch):
    """A private download cache, fast retries, online."""
    monkeypatch.setenv("ACCITURN_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ACCITURN_BACKOFF", "0.01")
    monkeypatch.delenv("ACCITURN_OFFLINE", raising=False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    return tmp_path


@pytest.fixture
def rel(tmp_path):
    """A small release with one clip per shard, to serve from a mirror."""
    return make_release(tmp_path / "release", videos=8, frames=10, seed=11, shard_target_bytes=1)


@pytest.fixture
def cli(capsys):
    """``acciturn ARGS`` in this process: (exit status, stdout, stderr)."""
    from acciturn_data.cli import main

    def run(*args):
        capsys.readouterr()
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:  # argparse
            rc = exc.code
        out = capsys.readouterr()
        return rc, out.out, out.err.strip()

    return run


def reseal(root: Path, index_updates=None):
    """After tampering with shards on purpose, refresh the index hashes given and the manifest,
    so that only the tampered member (not the manifest) tells the story."""
    root = Path(root)
    if index_updates:
        table = pq.read_table(root / "index.parquet")
        rows = table.to_pylist()
        for row in rows:
            for (key, col), value in index_updates.items():
                if row["key"] == key:
                    row[col] = value
                    if col == "sample_sha256" and row.get("sample_xxh3_128") is not None:  # of the bytes as they are now
                        with open(root / row["shard"], "rb") as f:
                            f.seek(row["sample_offset"])
                            row["sample_xxh3_128"] = xxh3_128_bytes(f.read(row["sample_size"]))
        pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), root / "index.parquet")
    manifest = json.loads((root / "manifest.json").read_text())
    listed = {e["path"] for e in manifest["files"]}
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.name != "manifest.json"):
        rel = path.relative_to(root).as_posix()
        data = path.read_bytes()
        entry = {"path": rel, "size": len(data), "sha256": hashlib.sha256(data).hexdigest(),
                 "role": "shard" if rel.endswith(".tar") else {"index.parquet": "index", "videos.parquet": "videos"}.get(rel, "other")}
        if rel in listed:
            for e in manifest["files"]:
                if e["path"] == rel:
                    e.update(entry)
        else:
            manifest["files"].append(entry)
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True))
