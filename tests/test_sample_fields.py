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


def _rewrite_first_record(release, edit):
    """Replace sample 0's JSON member by ``edit(member)`` (same length) and reseal the checksums,
    so that only the record itself is wrong; returns the sample's index row."""
    row = acciturn_data.load(split=None, source=release).rows.slice(0, 1).to_pylist()[0]
    shard = release / row["shard"]
    data = bytearray(shard.read_bytes())
    member = bytes(data[row["json_offset"]: row["json_offset"] + row["json_size"]])
    bad = edit(member, row)
    assert bad != member and len(bad) == len(member)
    data[row["json_offset"]: row["json_offset"] + row["json_size"]] = bad
    shard.write_bytes(bytes(data))
    span = bytes(data[row["sample_offset"]: row["sample_offset"] + row["sample_size"]])
    reseal(release, {(row["key"], "sample_sha256"): hashlib.sha256(span).hexdigest()})
    return row


def test_a_record_that_disagrees_with_the_index_is_refused(fresh_release):
    def other_frame(member, row):
        frame = f'"frame_index":{row["frame_index"]}'.encode()
        assert frame in member
        return member.replace(frame, f'"frame_index":{(row["frame_index"] + 7) % 10}'.encode())

    row = _rewrite_first_record(fresh_release, other_frame)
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


def test_selection_and_filter_arguments_do_not_mix(release):
    from acciturn_data import Selection

    sel = Selection(split="test")
    n_test = len(acciturn_data.load(release, selection=sel))
    assert n_test == len(acciturn_data.load(release, split="test"))
    for call in (lambda: acciturn_data.load(release, split="train", selection=sel),
                 lambda: acciturn_data.load(release, "train", selection=sel),
                 lambda: acciturn_data.load(release, selection=sel, categories=np.array(["car", "bus"])),
                 lambda: acciturn_data.open_release(release).select(Selection(), None, np.array(["car"]))):
        with pytest.raises(TypeError, match="not both"):
            call()


def test_numpy_numbers_are_degrees_and_other_types_are_refused(release):
    from acciturn_data import Selection
    from acciturn_data.errors import SelectionError

    r = acciturn_data.open_release(release)
    assert r.select(max_cali_err=np.float32(30)).num_rows == r.select(max_cali_err=30).num_rows > 0
    assert Selection(max_cali_err=np.int64(7)).max_cali_err == 7.0
    for bad in (True, "30", [7]):
        with pytest.raises(SelectionError, match="max_cali_err must be a number"):
            Selection(max_cali_err=bad)


def test_a_record_with_a_malformed_K_is_refused_naming_it(fresh_release):
    def short_K(member, row):
        start = member.index(b'"K":[[') + len(b'"K":[')
        end = member.index(b"]]", start) + 1
        return member[:start] + b"[0]" + b" " * (end - start - 3) + member[end:]

    row = _rewrite_first_record(fresh_release, short_K)
    ds = acciturn_data.load(split=None, source=fresh_release, validate_records=False)
    with pytest.raises(ReleaseError, match=rf"{row['key']}\.json: K is not 3x3 numbers"):
        ds[0]


def test_matrix_column_of_another_layout_is_read_or_refused_never_a_crash():
    values, valid = matrix_column(pa.array([list(range(9))], pa.list_(pa.float64(), 9)))  # flat, row-major
    assert valid.all() and np.array_equal(values[0], np.arange(9.0).reshape(3, 3))
    with pytest.raises(ValueError, match="3x3"):
        matrix_column(pa.array([["a"] * 9], pa.list_(pa.string(), 9)))


def test_an_index_column_of_another_type_is_refused_naming_it(fresh_release):
    import pyarrow.parquet as pq

    path = fresh_release / "index.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index("azimuth_deg")
    pq.write_table(table.set_column(i, "azimuth_deg", table["azimuth_deg"].cast(pa.float32())), path)
    reseal(fresh_release)
    with pytest.raises(ReleaseError, match="azimuth_deg is float, the format says double"):
        acciturn_data.open_release(fresh_release)
    from acciturn_data.verify import verify_release

    assert any("azimuth_deg is float" in p for p in verify_release(fresh_release))


def test_a_stream_view_shares_the_parsed_records_in_process_but_does_not_pickle_them(release):
    import pickle

    pytest.importorskip("torch")  # stream() gives an IterableDataset only with torch
    ds = acciturn_data.load(release, split=None)
    first = ds[0]
    view = ds.stream()
    assert view._fields() is ds._fields() and view._fields().parsed[0]
    assert np.array_equal(next(iter(view))["K"], first["K"])
    assert "_sample_fields" not in pickle.loads(pickle.dumps(view)).__dict__
