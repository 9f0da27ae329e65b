"""The streaming hot path gives the samples a plain reading gives, and every sample's arrays
are its own: a reference reader (pyarrow rows, ``tarfile`` members, the JSON record, Pillow)
against map-style, first and later streaming passes (later passes build a run's fields
together), and writes into one sample's arrays against other samples, re-reads and what the
dataset keeps."""

import io
import json
import subprocess
import sys
import tarfile

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

import acciturn_data
from acciturn_data.sample_fields import FEATURES
from acciturn_data.testing import make_release

MATRICES = ("R_sfm", "R_cali", "R_gt", "K")
NUMBERS = ("azimuth_deg", "elevation_deg", "inplane_deg", "cali_err_deg")


def reference(root, decode_mask=False):
    """key -> the sample as read without the loader: index row, tar members, JSON record."""
    members = {}
    for shard in sorted((root / "shards").glob("*.tar")):
        with tarfile.open(shard) as tar:
            for info in tar.getmembers():
                members[info.name] = tar.extractfile(info).read()
    out = {}
    for row in pq.read_table(root / "index.parquet").to_pylist():
        key = row["key"]
        record = json.loads(members[f"{key}.json"])
        image = Image.open(io.BytesIO(members[f"{key}.jpg"]))
        image.load()
        mask = None
        if decode_mask and f"{key}.mask.png" in members:
            mask = Image.open(io.BytesIO(members[f"{key}.mask.png"])).convert("L")
        sample = {"key": key, "image": image.convert("RGB"), "mask": mask}
        for name in ("video_id", "frame_index", "split", "category"):
            sample[name] = row[name]
        for name in ("R_sfm", "R_cali"):
            sample[name] = None if row[name] is None else np.asarray(row[name], dtype=np.float64)
        for name in ("R_gt", "K"):
            sample[name] = None if record.get(name) is None else np.asarray(record[name], dtype=np.float64)
        for name in NUMBERS:
            sample[name] = row[name]
        box = record.get("bbox_xyxy")
        sample["bbox_xyxy"] = None if box is None else [float(v) for v in box]
        out[key] = sample
    return out


def assert_same(got, want):
    """``got`` (a loader sample) equals ``want`` (a reference sample) in keys and their order,
    values, types, dtypes and shapes."""
    assert list(got) == list(FEATURES) == list(want)
    for name, value in want.items():
        mine = got[name]
        if name in ("image", "mask"):
            if value is None:
                assert mine is None, name
            else:
                assert mine.mode == value.mode and mine.size == value.size, name
                assert np.array_equal(np.asarray(mine), np.asarray(value)), name
        elif name in MATRICES:
            if value is None:
                assert mine is None, name
            else:
                assert isinstance(mine, np.ndarray) and mine.dtype == np.float64 and mine.shape == (3, 3), name
                assert mine.flags.c_contiguous and mine.flags.writeable, name
                assert np.array_equal(mine, value, equal_nan=True), name
        elif name in NUMBERS and value is not None and value != value:
            assert type(mine) is float and mine != mine, name
        else:
            assert type(mine) is type(value) and mine == value, (name, mine, value)


@pytest.fixture(scope="module", params=["calibrated", "uncalibrated"])
def hot_release(request, tmp_path_factory):
    """Several runs per shard (small shards, 3 shards), calibrated or not (R_cali and the
    angles None)."""
    calibrated = request.param == "calibrated"
    return make_release(tmp_path_factory.mktemp(request.param) / "release", videos=5, frames=9, seed=21,
                        calibrated=calibrated, shard_target_bytes=48 * 1024)


def test_every_way_of_reading_gives_the_reference_samples(hot_release):
    want = reference(hot_release)
    ds = acciturn_data.load(hot_release, split=None)
    assert len(ds) == len(want) and len(ds.shards) > 1
    first = list(ds)  # records read for the first time: sample by sample
    second = list(ds)  # every record kept: the run's fields made together
    assert [s["key"] for s in first] == [s["key"] for s in second] == ds.keys
    for a, b in zip(first, second):
        assert_same(a, want[a["key"]])
        assert_same(b, want[b["key"]])
    for i in range(len(ds)):
        assert_same(ds[i], want[ds.keys[i]])
    fresh = acciturn_data.load(hot_release, split=None)  # map-style before any streaming
    for i in reversed(range(len(fresh))):
        assert_same(fresh[i], want[fresh.keys[i]])
    shuffled = acciturn_data.load(hot_release, split=None, shuffle=True, seed=4, shuffle_buffer=5)
    got = list(shuffled) + list(shuffled)
    assert sorted(s["key"] for s in got) == sorted(ds.keys * 2)
    for s in got:
        assert_same(s, want[s["key"]])
    part = ds.filter(lambda row: row["frame_index"] % 3 != 1)  # runs broken by gaps
    for s in list(part) + list(part):
        assert_same(s, want[s["key"]])


def test_masks_and_transforms_see_the_same_samples(hot_release):
    want = reference(hot_release, decode_mask=True)
    ds = acciturn_data.load(hot_release, split=None, decode_mask=True)
    for s in list(ds) + list(ds):
        assert_same(s, want[s["key"]])
    seen = acciturn_data.load(hot_release, split=None, transform=lambda s: (s["key"], s["R_sfm"].sum()))
    passes = [list(seen), list(seen)]
    assert passes[0] == passes[1]
    assert [k for k, _ in passes[0]] == ds.keys
    assert all(total == want[key]["R_sfm"].sum() for key, total in passes[0])


def _scribble(sample):
    """Write into every array and list of ``sample``."""
    for name in MATRICES:
        if sample[name] is not None:
            sample[name][...] = -7.0
    if sample["bbox_xyxy"] is not None:
        sample["bbox_xyxy"][0] = -7.0


def test_writing_into_one_samples_arrays_changes_no_other_sample_nor_a_re_read(hot_release):
    want = reference(hot_release)
    ds = acciturn_data.load(hot_release, split=None)
    list(ds)  # records kept: later passes take the run path
    fields = ds._fields()
    stores = [fields.matrices["R_sfm"][0], fields.matrices["R_cali"][0], fields.record_matrices["R_gt"],
              fields.record_matrices["K"], fields.bbox]
    before = [store.copy() for store in stores]
    samples = list(ds)
    for j, sample in enumerate(samples):
        for name in MATRICES:
            if sample[name] is None:
                continue
            assert not any(np.shares_memory(sample[name], store) for store in stores), name
            for other in samples[j + 1:j + 3]:  # neighbours: most likely the same run
                for theirs in MATRICES:
                    if other[theirs] is not None:
                        assert not np.shares_memory(sample[name], other[theirs]), (name, theirs)
    for j in range(0, len(samples), 2):  # every other sample scribbled on, in place
        _scribble(samples[j])
    for j in range(1, len(samples), 2):
        assert_same(samples[j], want[samples[j]["key"]])
    for sample in list(ds):
        assert_same(sample, want[sample["key"]])
    for i in range(len(ds)):
        assert_same(ds[i], want[ds.keys[i]])
    for store, copy in zip(stores, before):
        assert np.array_equal(store, copy, equal_nan=True)
    one = ds[0]
    _scribble(one)
    assert_same(ds[0], want[ds.keys[0]])


def test_a_shard_changed_after_the_first_pass_is_refused_not_a_crash(tmp_path):
    """A shard overwritten or cut short in place after the first pass is reported
    (ReleaseError naming it), never read past its end. Run in a child process, so that a
    crash (e.g. SIGBUS, were shards ever mapped) would fail this test rather than end the
    test session."""
    root = make_release(tmp_path / "release", videos=3, frames=6, seed=2, shard_target_bytes=32 * 1024)
    last = pq.read_table(root / "index.parquet").to_pylist()[-1]
    assert last["sample_offset"] >= 4096  # the cut below leaves some of the shard
    code = f"""
import sys
from pathlib import Path
import pyarrow.parquet as pq
import acciturn_data
from acciturn_data.errors import ReleaseError
root = Path({str(root)!r})
rows = pq.read_table(root / "index.parquet").to_pylist()
ds = acciturn_data.load(root, split=None)
assert len(list(ds)) == len(rows)
last = rows[-1]
shard = root / last["shard"]
data = bytearray(shard.read_bytes())
data[last["jpg_offset"] + 100] ^= 0xFF  # same size, one byte flipped
shard.write_bytes(bytes(data))
for read in (lambda: list(ds), lambda: ds[len(ds) - 1]):
    try:
        read()
    except ReleaseError as exc:
        assert last["key"] in str(exc) and "corrupt" in str(exc), exc
    else:
        sys.exit("a flipped byte was not noticed")
# cut short in place, at a page boundary before the sample: its pages now lie past the end of the file
shard.write_bytes(bytes(data[: last["sample_offset"] // 4096 * 4096]))
for read in (lambda: list(ds), lambda: ds[len(ds) - 1]):
    try:
        read()
    except ReleaseError as exc:
        assert "truncated" in str(exc) and last["shard"] in str(exc), exc
    else:
        sys.exit("a truncated shard was not noticed")
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", (done.returncode, done.stdout, done.stderr)


def test_streaming_with_workers_gives_the_reference_samples(hot_release):
    torch = pytest.importorskip("torch")
    want = reference(hot_release)
    ds = acciturn_data.load(hot_release, split=None)
    loader = torch.utils.data.DataLoader(ds.stream(), batch_size=4, num_workers=2, collate_fn=list)
    got = [s for batch in loader for s in batch]
    assert sorted(s["key"] for s in got) == sorted(ds.keys)
    for s in got:
        assert_same(s, want[s["key"]])
