"""Integrity on every read at decode speed: the writer stores a fast xxh3-128 per sample, the
loader checks it on every read (sha256 where a release has none, or where the fast one is
wrong), and verify checks both."""

from __future__ import annotations

import hashlib
import json
import shutil

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import xxhash

import acciturn_data
from acciturn_data.errors import ReleaseError
from acciturn_data.format import INDEX_SCHEMA, SAMPLE_XXH3_128
from acciturn_data.hashing import sample_checksum_matches, xxh3_128_bytes
from acciturn_data.schema import SCHEMA_VERSION
from acciturn_data.verify import verify_release
from conftest import reseal


def _rows(root):
    return pq.read_table(root / "index.parquet").to_pylist()


def _span(root, row) -> bytes:
    with open(root / row["shard"], "rb") as f:
        f.seek(row["sample_offset"])
        return f.read(row["sample_size"])


def _flip_byte_in_place(root, row, at: int) -> None:
    """Change one byte of the sample's JPEG data in the shard file itself (same size, same inode)."""
    with open(root / row["shard"], "r+b") as f:
        f.seek(row["jpg_offset"] + at)
        byte = f.read(1)
        f.seek(row["jpg_offset"] + at)
        f.write(bytes([byte[0] ^ 0x5A]))


def test_the_writer_stores_xxh3_128_of_every_span(fresh_release):
    manifest = json.loads((fresh_release / "manifest.json").read_text())
    assert manifest["schema_version"] == SCHEMA_VERSION
    assert tuple(int(x) for x in SCHEMA_VERSION.split(".")) >= (1, 3, 0)  # the version that added the column
    table = pq.read_table(fresh_release / "index.parquet")
    assert table.schema.field(SAMPLE_XXH3_128).type == pa.string() == INDEX_SCHEMA.field(SAMPLE_XXH3_128).type
    rows = table.to_pylist()
    assert rows and all(r[SAMPLE_XXH3_128] == xxhash.xxh3_128_hexdigest(_span(fresh_release, r)) for r in rows)
    assert all(len(r[SAMPLE_XXH3_128]) == 32 for r in rows)
    assert all(r["sample_sha256"] == hashlib.sha256(_span(fresh_release, r)).hexdigest() for r in rows)


def test_checksum_rule_fast_first_then_sha256():
    data = b"some sample bytes" * 100
    fast, slow = xxh3_128_bytes(data), hashlib.sha256(data).hexdigest()
    assert sample_checksum_matches(data, slow, fast)
    assert sample_checksum_matches(data, "0" * 64, fast)  # the fast checksum decides when it matches
    assert sample_checksum_matches(data, slow, "0" * 32)  # a wrong fast checksum: sha256 decides
    assert sample_checksum_matches(data, slow, None)  # no fast checksum (releases before 1.3.0)
    assert not sample_checksum_matches(data, "0" * 64, "0" * 32)
    assert not sample_checksum_matches(data + b"x", slow, fast)
    assert not sample_checksum_matches(data + b"x", slow, None)


@pytest.mark.parametrize("access", ["map", "stream"])
def test_every_read_is_checked_not_only_the_first(fresh_release, access):
    ds = acciturn_data.load(fresh_release, split=None)
    row = ds.rows.slice(0, 1).to_pylist()[0]
    assert (ds[0] if access == "map" else next(iter(ds)))["key"] == row["key"]  # a good first read
    _flip_byte_in_place(fresh_release, row, at=100)
    with pytest.raises(ReleaseError, match=rf"sample {row['key']} .*does not match its sample_xxh3_128 and "
                                           r"sample_sha256 in index\.parquet \(corrupt shard\)"):
        ds[0] if access == "map" else next(iter(ds))


def test_reads_are_checked_by_the_fast_checksum(fresh_release):
    """A release whose sha256 column is wrong for one sample but whose xxh3-128 is right: every
    read is served (the loader checks xxh3-128, not sha256), and verify, which checks sha256
    as well, reports the sample."""
    row = _rows(fresh_release)[0]
    reseal(fresh_release, {(row["key"], "sample_sha256"): "0" * 64})
    ds = acciturn_data.load(fresh_release, split=None)
    assert ds[0]["key"] == row["key"] and [s["key"] for s in ds] == ds.keys
    problems = verify_release(fresh_release)
    assert any(f"sample {row['key']}" in p and "does not match its sha256" in p for p in problems), problems


def test_a_wrong_fast_checksum_falls_back_to_sha256_and_verify_names_it(fresh_release):
    row = _rows(fresh_release)[0]
    reseal(fresh_release, {(row["key"], SAMPLE_XXH3_128): "0" * 32})
    ds = acciturn_data.load(fresh_release, split=None)
    assert ds[0]["key"] == row["key"] and next(iter(ds))["key"] == row["key"]  # the bytes are good: sha256 says so
    problems = verify_release(fresh_release)
    assert problems == [f"{fresh_release / row['shard']}: sample {row['key']} matches its sha256 but not its "
                        f"sample_xxh3_128 '{'0' * 32}' in index.parquet (the index's fast checksum is wrong)"]


def _without_fast_checksums(root, out):
    shutil.copytree(root, out)
    table = pq.read_table(out / "index.parquet")
    pq.write_table(table.drop_columns([SAMPLE_XXH3_128]), out / "index.parquet")
    reseal(out)
    return out


def test_a_release_written_before_schema_1_3_reads_with_sha256(fresh_release, tmp_path):
    old = _without_fast_checksums(fresh_release, tmp_path / "old")
    ds = acciturn_data.load(old, split=None)
    new = acciturn_data.load(fresh_release, split=None)
    assert SAMPLE_XXH3_128 not in ds.rows.column_names
    assert [s["key"] for s in ds] == new.keys and ds[3]["image"].tobytes() == new[3]["image"].tobytes()
    assert verify_release(old) == []
    row = _rows(old)[2]
    _flip_byte_in_place(old, row, at=50)
    with pytest.raises(ReleaseError, match=rf"sample {row['key']} .*does not match its sample_sha256 in index\.parquet"):
        ds[2]
    assert any(f"sample {row['key']}" in p and "sha256" in p for p in verify_release(old))


def test_a_fast_checksum_column_of_another_type_is_refused(fresh_release):
    table = pq.read_table(fresh_release / "index.parquet")
    i = table.column_names.index(SAMPLE_XXH3_128)
    table = table.set_column(i, pa.field(SAMPLE_XXH3_128, pa.int64()), pa.array(range(table.num_rows), pa.int64()))
    pq.write_table(table, fresh_release / "index.parquet")
    reseal(fresh_release)
    with pytest.raises(ReleaseError, match=r"index\.parquet: column sample_xxh3_128 is int64, the format says string"):
        acciturn_data.load(fresh_release, split=None)
    assert any("column sample_xxh3_128 is int64" in p for p in verify_release(fresh_release))
