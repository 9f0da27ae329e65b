"""Hostile releases whose index and records agree: `verify` lists what is wrong and the loader
refuses it with a `ReleaseError` naming the shard and member, never serving what a tar reader
would not, never decoding a bomb, never crashing on hostile JSON."""

import hashlib
import io
import json
import tarfile

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import acciturn_data
from acciturn_data import ReleaseError
from acciturn_data.verify import verify_release

from conftest import reseal


def _index(root):
    return pq.read_table(root / "index.parquet")


def _first(root):
    return _index(root).to_pylist()[0]


def _repack(root, shard, data, records=None):
    """Rewrite ``shard`` member by member (same tar metadata as the writer), with member data
    replaced from ``data`` (name -> bytes) and records from ``records`` (key -> dict, written as
    JSON); refresh that shard's index rows (offsets, sizes, sha256, the record's index fields)
    and the manifest, so index, records and manifest agree."""
    path = root / shard
    with tarfile.open(path) as tar:
        members = [(m.name, tar.extractfile(m).read()) for m in tar]
    for key, record in (records or {}).items():
        data = dict(data, **{f"{key}.json": json.dumps(record).encode()})
    out = io.BytesIO()
    places = {}
    with tarfile.open(fileobj=out, mode="w", format=tarfile.GNU_FORMAT) as tar:
        for name, body in members:
            body = data.get(name, body)
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(body), 0, 0o644
            tar.addfile(info, io.BytesIO(body))
            places[name] = (tar.offset - -(-len(body) // 512) * 512, len(body))
    path.write_bytes(out.getvalue())
    blob = out.getvalue()
    table = _index(root)
    rows = table.to_pylist()
    for row in rows:
        if row["shard"] != shard:
            continue
        for m, suffix in (("jpg", "jpg"), ("json", "json"), ("mask", "mask.png")):
            if row[f"{m}_offset"] is not None:
                row[f"{m}_offset"], row[f"{m}_size"] = places[f"{row['key']}.{suffix}"]
        last = "mask" if row["mask_offset"] is not None else "json"
        row["sample_offset"] = row["jpg_offset"]
        row["sample_size"] = row[f"{last}_offset"] + row[f"{last}_size"] - row["sample_offset"]
        row["sample_sha256"] = hashlib.sha256(blob[row["sample_offset"]: row["sample_offset"] + row["sample_size"]]).hexdigest()
        record = (records or {}).get(row["key"])
        if record is not None:
            for col in ("R_sfm", "R_cali", "azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg"):
                row[col] = record[col]
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), root / "index.parquet")
    reseal(root)


def _record(root, row):
    with open(root / row["shard"], "rb") as f:
        f.seek(row["json_offset"])
        return json.loads(f.read(row["json_size"]))


def _position(ds, key):
    return ds.keys.index(key)


# -- 3: a planted download.json ---------------------------------------------------------------

def test_a_planted_download_record_does_not_stop_verify_checking(fresh_release):
    root = fresh_release
    shards = sorted({r["shard"] for r in _index(root).to_pylist()})
    for shard in shards:  # one flipped byte in every shard
        data = bytearray((root / shard).read_bytes())
        data[_index(root).filter(pa.compute.equal(_index(root)["shard"], shard))["jpg_offset"][0].as_py() + 40] ^= 0xFF
        (root / shard).write_bytes(bytes(data))
    (root / "download.json").write_text('{"format":"acciturn-download","version":1,"files":{}}')
    problems = verify_release(root)
    text = "\n".join(problems)
    for shard in shards:
        assert f"{root / shard}: sha256" in text and f"{root / shard}: sample" in text, text
    assert f"{root / 'download.json'}: in the release folder but not listed" in text


# -- 4: sparse and other non-regular members ---------------------------------------------------

def _make_sparse(root, row, member):
    """Turn the tar header of ``member`` (jpg or json) of ``row`` into a GNU sparse header
    whose map covers the stored bytes: tarfile returns them under that name, as a sparse file."""
    path = root / row["shard"]
    data = bytearray(path.read_bytes())
    h = row[f"{member}_offset"] - 512
    header = data[h: h + 512]
    header[156:157] = tarfile.GNUTYPE_SPARSE
    size = row[f"{member}_size"]
    header[386:398] = b"%011o\0" % 0
    header[398:410] = b"%011o\0" % size
    header[483:495] = b"%011o\0" % size
    header[148:156] = b" " * 8
    header[148:156] = b"%06o\0 " % tarfile.calc_chksums(bytes(header))[0]
    data[h: h + 512] = header
    path.write_bytes(bytes(data))
    span = bytes(data[row["sample_offset"]: row["sample_offset"] + row["sample_size"]])
    reseal(root, {(row["key"], "sample_sha256"): hashlib.sha256(span).hexdigest()})


@pytest.mark.parametrize("member", ["jpg", "json"])
def test_a_sparse_member_is_refused_by_verify_and_the_loader(fresh_release, member):
    root = fresh_release
    row = _first(root)
    _make_sparse(root, row, member)
    name = f"{row['key']}.{member}"
    with tarfile.open(root / row["shard"]) as tar:  # what a tar reader sees: a sparse member
        assert tar.getmember(name).type == tarfile.GNUTYPE_SPARSE
    text = "\n".join(verify_release(root))
    assert f"member {name} is a GNU sparse file, not a regular file" in text, text
    ds = acciturn_data.load(root, split=None)
    with pytest.raises(ReleaseError, match=f"member {name} is a GNU sparse file, not a regular file"):
        ds[_position(ds, row["key"])]
    with pytest.raises(ReleaseError, match=f"{row['shard']}: member {name} is a GNU sparse file"):
        list(ds)
    others = acciturn_data.load(root, split=None, video_ids=[v for v in set(ds.video_ids) if v != row["video_id"]])
    assert len(list(others)) == len(others)  # the other clips still load


# -- 5: rotations that are not rotations -------------------------------------------------------

@pytest.mark.parametrize("kind, expected", [
    ("inf", "holds NaN or inf"),
    ("zeros", "is singular, not a rotation"),
    ("reflection", "is a reflection, not a rotation"),
    ("scaled", "is not a rotation (max |RᵀR - I|"),
])
def test_an_r_sfm_that_is_no_rotation_is_refused(fresh_release, kind, expected):
    root = fresh_release
    row = _first(root)
    record = _record(root, row)
    R = np.asarray(record["R_sfm"])
    record["R_sfm"] = {"inf": np.where(np.eye(3) > 0, np.inf, R), "zeros": np.zeros((3, 3)), "reflection": -R,
                       "scaled": R * 1e6}[kind].tolist()
    _repack(root, row["shard"], {}, {row["key"]: record})
    text = "\n".join(verify_release(root))
    assert f"have an R_sfm that is not a rotation: {row['key']} of {row['shard']} ({expected}" in text, text
    assert "disagrees" not in text
    ds = acciturn_data.load(root, split=None)
    with pytest.raises(ReleaseError, match=f"sample {row['key']}: R_sfm {expected[:12]}"):
        ds[_position(ds, row["key"])]


# -- 7: decompression bombs --------------------------------------------------------------------

def _claim_size(jpeg, width, height):
    """The JPEG with its frame header (SOF0) claiming ``width`` × ``height`` pixels."""
    data = bytearray(jpeg)
    at = data.index(b"\xff\xc0")
    data[at + 5: at + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


@pytest.mark.parametrize("pixels", [12000, 20000])
def test_a_crop_larger_than_its_record_is_never_decoded(fresh_release, pixels):
    root = fresh_release
    row = _first(root)
    with open(root / row["shard"], "rb") as f:
        f.seek(row["jpg_offset"])
        jpeg = f.read(row["jpg_size"])
    _repack(root, row["shard"], {f"{row['key']}.jpg": _claim_size(jpeg, pixels, pixels)})
    name = f"{row['key']}.jpg"
    text = "\n".join(verify_release(root))
    assert f"{root / row['shard']}: member {name}" in text, text
    assert (f"is {pixels}x{pixels} pixels, the record says 64x64" in text) or "decompression bomb" in text, text
    ds = acciturn_data.load(root, split=None)
    with pytest.raises(ReleaseError, match=f"{row['shard']}: member {name}.*(pixels.*64x64|refused before decoding)"):
        ds[_position(ds, row["key"])]


def test_a_crop_cut_short_is_unreadable_not_padded(fresh_release):
    """A crop cut inside its scan, index and manifest made to agree: the loader (which decodes
    such a crop straight into its record's size) refuses it rather than padding it."""
    root = fresh_release
    row = _first(root)
    with open(root / row["shard"], "rb") as f:
        f.seek(row["jpg_offset"])
        jpeg = f.read(row["jpg_size"])
    _repack(root, row["shard"], {f"{row['key']}.jpg": jpeg[: len(jpeg) // 2]})
    name = f"{row['key']}.jpg"
    for ahead in (True, False):
        ds = acciturn_data.load(root, split=None, read_ahead=ahead)
        with pytest.raises(ReleaseError, match=f"{row['shard']}: member {name}: unreadable JPEG"):
            ds[_position(ds, row["key"])]
        with pytest.raises(ReleaseError, match=f"{row['shard']}: member {name}: unreadable JPEG"):
            list(ds)


# -- 8: hostile JSON -----------------------------------------------------------------------------

@pytest.mark.parametrize("body, expected", [
    (b"[" * 100000 + b"]" * 100000, "is not usable JSON (nested too deeply)"),
    (b'{"key": ' + b"7" * 5000 + b"}", "is not JSON (Exceeds the limit"),
])
def test_hostile_json_records_are_listed_and_refused(fresh_release, body, expected):
    root = fresh_release
    row = _first(root)
    _repack(root, row["shard"], {f"{row['key']}.json": body})
    name = f"{row['key']}.json"
    problems = verify_release(root)
    assert f"{root / row['shard']}: member {name} {expected}" in "\n".join(problems), problems
    ds = acciturn_data.load(root, split=None)
    with pytest.raises(ReleaseError) as err:
        ds[_position(ds, row["key"])]
    assert f"member {name} {expected}" in str(err.value)
