"""A sample's fields come from index.parquet where it holds them and from the record otherwise;
the two must agree, and a sample read again is the same sample."""

import hashlib

import numpy as np
import pyarrow as pa
import pytest

import acciturn_data
from acciturn_data.errors import ReleaseError
from acciturn_data.sample_fields import matrix_column
from conftest import reseal


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if k in ("image", "mask"):
            continue
        if isinstance(a[k], np.ndarray):
            assert np.array_equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], k


def test_second_read_equals_first_and_arrays_are_fresh(release):
    ds = acciturn_data.load(split=None, source=release)
    first = [ds[i] for i in range(len(ds))]
    again = [ds[i] for i in range(len(ds))] + list(ds)
    for a, b in zip(first * 2, again):
        _same(a, b)
    first[0]["R_sfm"][:] = 0  # a caller may write into its sample; later reads are untouched
    assert np.allclose(ds[0]["R_sfm"] @ ds[0]["R_sfm"].T, np.eye(3))
    assert first[1]["R_gt"] is not None and first[1]["K"] is not None and len(first[1]["bbox_xyxy"]) == 4


def test_a_record_that_disagrees_with_the_index_is_refused(fresh_release):
    ds = acciturn_data.load(split=None, source=fresh_release)
    row = ds.rows.slice(0, 1).to_pylist()[0]
    shard = fresh_release / row["shard"]
    data = bytearray(shard.read_bytes())
    member = bytes(data[row["json_offset"]: row["json_offset"] + row["json_size"]])
    frame = f'"frame_index":{row["frame_index"]}'.encode()
    other = f'"frame_index":{(row["frame_index"] + 7) % 10}'.encode()
    assert frame in member and len(frame) == len(other) and other != frame
    data[row["json_offset"]: row["json_offset"] + row["json_size"]] = member.replace(frame, other)
    shard.write_bytes(bytes(data))
    span = bytes(data[row["sample_offset"]: row["sample_offset"] + row["sample_size"]])
    reseal(fresh_release, {(row["key"], "sample_sha256"): hashlib.sha256(span).hexdigest()})
    ds = acciturn_data.load(split=None, source=fresh_release)
    with pytest.raises(ReleaseError, match=rf"{row['key']}\.json and index.parquet disagree on frame_index"):
        ds[0]


def test_matrix_column_reads_nulls_and_refuses_ragged_cells():
    t = pa.list_(pa.list_(pa.float64(), 3), 3)
    eye = np.eye(3).tolist()
    values, valid = matrix_column(pa.chunked_array([pa.array([eye, None], t), pa.array([(2 * np.eye(3)).tolist()], t)]))
    assert valid.tolist() == [True, False, True]
    assert np.array_equal(values[0], np.eye(3)) and np.isnan(values[1]).all() and values[2][1, 1] == 2
    with pytest.raises(ValueError):
        matrix_column(pa.array([[[1.0, 2.0], [3.0]]]))
