"""`verify` lists everything a third-party reader would trip on, in one run; the loader refuses
an index with duplicated or out-of-range rows instead of serving them."""

import io
import tarfile

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import acciturn_data
from acciturn_data import ReleaseError
from acciturn_data.verify import verify_release

from conftest import reseal

SHARD = "shards/train-000000.tar"


def _append_members(path, members):
    with tarfile.open(path, "a", format=tarfile.GNU_FORMAT) as tar:
        for info, data in members:
            tar.addfile(info, io.BytesIO(data) if data is not None else None)


def _info(name, kind=tarfile.REGTYPE, size=0, linkname=""):
    info = tarfile.TarInfo(name)
    info.type, info.size, info.linkname = kind, size, linkname
    if kind == tarfile.CHRTYPE:
        info.devmajor, info.devminor = 1, 3
    return info


def _rows(root):
    return pq.read_table(root / "index.parquet")


def _write_rows(root, table, rows):
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), root / "index.parquet")
    reseal(root)


def test_tar_members_that_are_not_plain_or_repeat_are_all_listed(fresh_release):
    root = fresh_release
    key = _rows(root)["key"][0].as_py()
    other_jpeg = b"\xff\xd8\xff\xe0 not the original image \xff\xd9"
    _append_members(root / SHARD, [
        (_info(f"{key}.jpg", size=len(other_jpeg)), other_jpeg),   # a second member under the same name
        (_info("evil.jpg", tarfile.SYMTYPE, linkname="/etc/passwd"), None),
        (_info("hard.json", tarfile.LNKTYPE, linkname=f"{key}.json"), None),
        (_info("dev.jpg", tarfile.CHRTYPE), None),
        (_info("../../escape.json", size=2), b"{}"),
    ])
    reseal(root)
    problems = verify_release(root)
    text = "\n".join(problems)
    assert f"member name {key}.jpg appears 2 times" in text
    assert "member evil.jpg is a symbolic link to /etc/passwd, not a regular file" in text
    assert f"member hard.json is a hard link to {key}.json" in text
    assert "member dev.jpg is a character device" in text
    assert "member name '../../escape.json' is not a plain relative name" in text


def test_files_the_manifest_does_not_list_are_reported(fresh_release):
    root = fresh_release
    (root / "notes.txt").write_text("hello")
    (root / "shards" / "train-999999.tar").write_bytes(b"")
    (root / "README.md").write_text("# staged by acciturn publish")  # allowed: publish metadata
    problems = verify_release(root)
    assert sorted(p for p in problems if "not listed" in p) == [
        f"{root / 'notes.txt'}: in the release folder but not listed in manifest.json",
        f"{root / 'shards/train-999999.tar'}: in the release folder but not listed in manifest.json",
    ]
    assert len(problems) == 2, problems


def test_duplicated_index_row_is_reported_and_refused_by_the_loader(fresh_release):
    root = fresh_release
    table = _rows(root)
    rows = table.to_pylist()
    dup = rows[3]["key"]
    _write_rows(root, table, rows[:4] + [dict(rows[3])] + rows[4:])
    problems = verify_release(root)
    assert any(f"1 key(s) have more than one row (e.g. {dup})" in p for p in problems), problems
    with pytest.raises(ReleaseError, match=f"more than one row .*{dup}"):
        acciturn_data.load(split=None, source=root)


@pytest.mark.parametrize("column, value", [("sample_size", -5), ("sample_size", 2**62), ("sample_offset", -1),
                                           ("sample_offset", 2**62), ("jpg_size", 2**62), ("json_offset", -(2**62))])
def test_negative_or_huge_ranges_are_reported_not_read(fresh_release, column, value):
    root = fresh_release
    table = _rows(root)
    rows = table.to_pylist()
    rows[2][column] = value
    key = rows[2]["key"]
    _write_rows(root, table, rows)
    problems = verify_release(root)  # no OSError, OverflowError or MemoryError
    assert any(key in p and ("byte range" in p) for p in problems), problems
    with pytest.raises(ReleaseError, match=key):
        acciturn_data.load(split=None, source=root)


def test_every_missing_shard_is_listed(fresh_release):
    root = fresh_release
    shards = sorted(p for p in (root / "shards").iterdir())
    assert len(shards) >= 3
    gone = [shards[0], shards[-1]]
    for p in gone:
        p.unlink()
    middle = shards[1]
    data = bytearray(middle.read_bytes())
    data[700] ^= 0xFF  # inside the first member's data
    middle.write_bytes(bytes(data))
    problems = verify_release(root)
    for p in gone:
        assert any(str(p) in q and "missing" in q for q in problems), problems
    # the shards that are there were still checked in the same run
    assert any(str(middle) in q and "sha256" in q for q in problems), problems


def test_one_run_reports_problems_of_every_kind_together(fresh_release):
    root = fresh_release
    table = _rows(root)
    rows = table.to_pylist()
    _write_rows(root, table, rows + [dict(rows[0])])
    _append_members(root / SHARD, [(_info("link.jpg", tarfile.SYMTYPE, linkname="x"), None)])
    reseal(root)
    (root / "stray.bin").write_bytes(b"x")
    last = sorted((root / "shards").iterdir())[-1]
    last.unlink()
    text = "\n".join(verify_release(root))
    for needle in ("more than one row", "link.jpg is a symbolic link", "stray.bin: in the release folder", f"{last}: listed"):
        assert needle in text, (needle, text)
