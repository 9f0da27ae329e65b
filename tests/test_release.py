"""Writer and loader on real shards, parquet and manifests."""

import hashlib
import io
import json
import os
import tarfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

import acciturn_data
from acciturn_data import ReleaseError, so3
from acciturn_data.testing import make_release
from acciturn_data.verify import verify_release
from helpers import file_hashes


def test_release_is_byte_for_byte_deterministic(tmp_path):
    a = make_release(tmp_path / "a", videos=5, frames=6, seed=9)
    b = make_release(tmp_path / "b", videos=5, frames=6, seed=9)
    assert file_hashes(a) == file_hashes(b)
    c = make_release(tmp_path / "c", videos=5, frames=6, seed=10)
    assert file_hashes(a) != file_hashes(c)


def test_layout_and_tar_metadata(release):
    manifest = json.loads((release / "manifest.json").read_text())
    listed = {e["path"] for e in manifest["files"]}
    on_disk = {p.relative_to(release).as_posix() for p in release.rglob("*") if p.is_file()} - {"manifest.json"}
    assert listed == on_disk
    index = pq.read_table(release / "index.parquet").to_pylist()
    for shard in sorted({r["shard"] for r in index}):
        with tarfile.open(release / shard) as tar:
            names = tar.getnames()
            for info in tar:
                assert info.mtime == 0 and info.uid == 0 and info.uname == ""
        keys = [n.split(".", 1)[0] for n in names]
        assert all("." not in k for k in keys)
        vids = [k.split("__")[0] for k in keys]
        # all frames of a clip are contiguous
        runs = [v for i, v in enumerate(vids) if i == 0 or vids[i - 1] != v]
        assert len(runs) == len(set(runs))
        split = shard.split("/")[-1].split("-")[0]
        assert {r["split"] for r in index if r["shard"] == shard} == {split}


def test_index_offsets_point_at_members(release):
    index = pq.read_table(release / "index.parquet").to_pylist()
    for row in index[:20]:
        with tarfile.open(release / row["shard"]) as tar:
            info = tar.getmember(row["key"] + ".jpg")
            assert info.offset_data == row["jpg_offset"] and info.size == row["jpg_size"]


def test_directory_without_manifest_is_refused(tmp_path, fresh_release):
    (fresh_release / "manifest.json").unlink()
    with pytest.raises(ReleaseError, match="not a release: manifest.json is missing"):
        acciturn_data.load(source=fresh_release)


def test_other_major_schema_version_is_refused(fresh_release):
    path = fresh_release / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["schema_version"] = "2.0.0"
    path.write_text(json.dumps(manifest))
    with pytest.raises(ReleaseError, match="schema version 2.0.0 is not supported"):
        acciturn_data.load(source=fresh_release)


def test_writer_refuses_existing_output(tmp_path):
    make_release(tmp_path / "r", videos=2, frames=3)
    from acciturn_data.writer import write_release

    with pytest.raises(FileExistsError):
        write_release(tmp_path / "r", [], name="x", version="0.0.1", build_config={})


@pytest.mark.parametrize("split,max_err,cats", [("train", None, None), ("train", 7, None), ("test", 20, None),
                                                (["train", "val"], 15, ["car"]), (None, None, None), ("val", 0.5, None)])
def test_filtering_is_exact(release, split, max_err, cats):
    ds = acciturn_data.load(split=split, max_cali_err=max_err, categories=cats, source=release)
    table = pq.read_table(release / "index.parquet")
    videos = pq.read_table(release / "videos.parquet").to_pylist()
    ok = {v["video_id"] for v in videos
          if (split is None or v["split"] in ([split] if isinstance(split, str) else split))
          and (max_err is None or v["cali_err_deg"] is not None and v["cali_err_deg"] <= max_err)
          and v["status"] == "ok"}
    expected = [k for k, vid in zip(table["key"].to_pylist(), table["video_id"].to_pylist()) if vid in ok]
    assert len(ds) == len(expected)
    assert sorted(ds.keys) == sorted(expected)
    assert sorted(s["key"] for s in ds) == sorted(expected)


def test_video_filter_and_spread_of_calibration_errors(release):
    videos = pq.read_table(release / "videos.parquet")
    errs = [e for e in videos["cali_err_deg"].to_pylist() if e is not None]
    assert min(errs) < 3 and max(errs) > 25
    ds = acciturn_data.load(split=None, video_ids=["clip0001", "clip0004"], source=release)
    assert set(ds.video_ids) == {"clip0001", "clip0004"}


def test_uncalibrated_release_refuses_max_cali_err(tmp_path):
    rel = make_release(tmp_path / "u", videos=3, frames=4, calibrated=False)
    assert json.loads((rel / "manifest.json").read_text())["calibrated"] is False
    assert len(acciturn_data.load("train", source=rel)) > 0
    with pytest.raises(ReleaseError, match="not calibrated"):
        acciturn_data.load("train", max_cali_err=7, source=rel)


def test_excluded_shards_are_never_opened(tmp_path):
    rel = make_release(tmp_path / "r", videos=10, frames=10, seed=2, shard_target_bytes=1)
    ds = acciturn_data.load("train", max_cali_err=7, source=rel)
    assert 0 < len(ds.shards) < len(list((rel / "shards").glob("train-*.tar")))
    for shard in (rel / "shards").glob("*.tar"):
        if shard.relative_to(rel).as_posix() not in ds.shards:
            shard.unlink()  # would raise on any attempt to open it
    keys = [s["key"] for s in ds]
    assert sorted(keys) == sorted(ds.keys)
    assert [ds[i]["key"] for i in range(len(ds))] == ds.keys


def test_sample_contents(release):
    ds = acciturn_data.load("train", source=release, decode_mask=True)
    s = ds[3]
    assert isinstance(s["image"], Image.Image) and s["image"].mode == "RGB"
    assert s["mask"].mode == "L" and s["mask"].size == s["image"].size
    for k in ("R_sfm", "R_cali", "R_gt", "K"):
        assert s[k].shape == (3, 3) and s[k].dtype == np.float64
    assert so3.is_rotation(s["R_sfm"]) and so3.is_rotation(s["R_cali"])
    np.testing.assert_allclose(so3.euler_to_matrix(s["azimuth_deg"], s["elevation_deg"], s["inplane_deg"], degrees=True),
                               s["R_cali"], atol=1e-9)
    assert ds[-1]["key"] == ds.keys[-1]
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_calibrated_rotations_agree_with_ground_truth_on_clean_clips(release):
    # the fixture's SfM frame S is undone by delta up to the canonical (here: true) frame
    ds = acciturn_data.load(split=None, max_cali_err=2, source=release)
    assert len(ds) > 0
    errs = [float(so3.geodesic_deg(s["R_cali"], s["R_gt"])) for s in ds]
    assert np.median(errs) < 3


def test_streaming_and_map_style_return_identical_samples(release):
    ds = acciturn_data.load(split=None, source=release, decode_mask=True)
    streamed = {s["key"]: s for s in ds}
    assert len(streamed) == len(ds)
    for i in range(0, len(ds), 7):
        a, b = ds[i], streamed[ds.keys[i]]
        assert a.keys() == b.keys()
        for k, v in a.items():
            if isinstance(v, Image.Image):
                assert v.tobytes() == b[k].tobytes()
            elif isinstance(v, np.ndarray):
                np.testing.assert_array_equal(v, b[k])
            else:
                assert v == b[k]


def test_shuffle_is_seeded_and_changes_with_epoch(release):
    ds = acciturn_data.load("train", source=release, shuffle=True, seed=1, shuffle_buffer=10,
                            transform=lambda s: s["key"])
    e0 = list(ds)
    assert list(ds) == e0
    ds.set_epoch(1)
    e1 = list(ds)
    assert sorted(e1) == sorted(e0) and e1 != e0
    other = acciturn_data.load("train", source=release, shuffle=True, seed=2, shuffle_buffer=10,
                               transform=lambda s: s["key"])
    assert list(other) != e0


def test_ranks_partition_every_sample_exactly_once(release):
    seen = []
    for rank in range(3):
        ds = acciturn_data.load(split=None, source=release, shuffle=True, seed=4, rank=rank, world_size=3,
                                transform=lambda s: s["key"])
        ds.set_epoch(2)
        seen += list(ds)
    assert sorted(seen) == sorted(acciturn_data.load(split=None, source=release).keys)


def test_video_partition_keeps_clips_whole(release):
    per_rank = []
    for rank in range(2):
        ds = acciturn_data.load(split=None, source=release, partition="video", rank=rank, world_size=2,
                                transform=lambda s: s["video_id"])
        per_rank.append(set(ds))
    assert per_rank[0] and per_rank[1] and not (per_rank[0] & per_rank[1])


def test_torch_dataloader_workers_and_ranks_see_each_sample_once(release):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    from acciturn_data.loader import IndexSampler

    everything = sorted(acciturn_data.load(split=None, source=release).keys)
    seen_stream, seen_map = [], []
    for rank in range(2):
        ds = acciturn_data.load(split=None, source=release, shuffle=True, seed=7, rank=rank, world_size=2,
                                transform=lambda s: s["key"])
        ds.set_epoch(3)
        stream = ds.stream()
        assert isinstance(stream, torch.utils.data.IterableDataset)
        seen_stream += [k for batch in DataLoader(stream, batch_size=4, num_workers=2) for k in batch]
        sampler = IndexSampler(len(ds), rank=rank, world_size=2, seed=7)
        seen_map += [k for batch in DataLoader(ds, batch_size=4, num_workers=2, sampler=sampler) for k in batch]
    assert sorted(seen_stream) == everything
    assert sorted(seen_map) == everything


def test_plain_webdataset_reads_every_sample(release):
    import webdataset as wds

    shards = sorted(str(p) for p in (release / "shards").glob("*.tar"))
    keys = []
    for sample in wds.WebDataset(shards, shardshuffle=False).decode("pil"):
        assert isinstance(sample["jpg"], Image.Image) and sample["json"]["key"] == sample["__key__"]
        keys.append(sample["__key__"])
    assert sorted(keys) == sorted(pq.read_table(release / "index.parquet")["key"].to_pylist())


def test_hugging_face_datasets_reads_every_sample(release, tmp_path):
    datasets = pytest.importorskip("datasets")
    shards = sorted(str(p) for p in (release / "shards").glob("*.tar"))
    ds = datasets.load_dataset("webdataset", data_files={"everything": shards}, split="everything",
                               cache_dir=str(tmp_path / "hf-cache"))
    assert sorted(ds["__key__"]) == sorted(pq.read_table(release / "index.parquet")["key"].to_pylist())
    assert ds[0]["json"]["schema_version"].startswith("1.")


# ---- corruption -----------------------------------------------------------------------

def _row(rel, n=0):
    return pq.read_table(rel / "index.parquet").to_pylist()[n]


def test_flipped_byte_is_reported_by_verify_and_loader(fresh_release):
    row = _row(fresh_release, 2)
    shard = fresh_release / row["shard"]
    data = bytearray(shard.read_bytes())
    data[row["jpg_offset"] + 100] ^= 0xFF
    shard.write_bytes(bytes(data))
    problems = verify_release(fresh_release)
    assert any(row["shard"] in p and "sha256" in p and "manifest" in p for p in problems)
    assert any(f"sample {row['key']}" in p and f"{row['key']}.jpg" in p for p in problems)
    ds = acciturn_data.load(split=None, source=fresh_release)
    with pytest.raises(ReleaseError, match=rf"{row['shard']}: sample {row['key']}.*{row['key']}\.jpg"):
        ds[ds.keys.index(row["key"])]
    with pytest.raises(ReleaseError, match=row["shard"]):
        list(ds)


def test_truncated_shard_is_reported(fresh_release):
    row = pq.read_table(fresh_release / "index.parquet").to_pylist()[-1]
    shard = fresh_release / row["shard"]
    data = shard.read_bytes()
    shard.write_bytes(data[: row["jpg_offset"] + 10])
    problems = verify_release(fresh_release)
    assert any(row["shard"] in p and ("truncated" in p or "unreadable" in p) for p in problems)
    ds = acciturn_data.load(split=None, source=fresh_release)
    with pytest.raises(ReleaseError, match=rf"{row['shard']}.*truncated"):
        ds[len(ds) - 1]


def _rewrite_shard(shard, keep=lambda info: True, extra=()):
    """Rewrite a shard's tar keeping the members ``keep`` accepts, then append ``extra``
    (``(name, bytes)``; appended, so indexed offsets of earlier members stay valid)."""
    with tarfile.open(shard) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(shard, "w", format=tarfile.GNU_FORMAT) as tar:
        for info, data in members:
            if keep(info):
                tar.addfile(info, io.BytesIO(data))
        for name, data in extra:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def test_missing_member_is_reported(fresh_release):
    from conftest import reseal

    row = _row(fresh_release, 1)
    _rewrite_shard(fresh_release / row["shard"], keep=lambda info: info.name != row["key"] + ".jpg")
    reseal(fresh_release)
    problems = verify_release(fresh_release)
    assert any(row["shard"] in p and f"member {row['key']}.jpg is missing" in p for p in problems)
    ds = acciturn_data.load(split=None, source=fresh_release)
    with pytest.raises(ReleaseError, match=row["shard"]):
        ds[ds.keys.index(row["key"])]


def test_record_violating_schema_is_reported(fresh_release):
    from conftest import reseal

    row = _row(fresh_release, 0)
    shard = fresh_release / row["shard"]
    data = bytearray(shard.read_bytes())
    member = bytes(data[row["json_offset"]: row["json_offset"] + row["json_size"]])
    bad = member.replace(b'"split":"train"', b'"split":"trian"')
    assert bad != member and len(bad) == len(member)
    data[row["json_offset"]: row["json_offset"] + row["json_size"]] = bad
    shard.write_bytes(bytes(data))
    span = bytes(data[row["sample_offset"]: row["sample_offset"] + row["sample_size"]])
    reseal(fresh_release, {(row["key"], "sample_sha256"): hashlib.sha256(span).hexdigest()})
    problems = verify_release(fresh_release)
    assert any(row["shard"] in p and f"{row['key']}.json violates the sample schema" in p and "split" in p
               for p in problems)
    ds = acciturn_data.load(split=None, source=fresh_release)
    with pytest.raises(ReleaseError, match=rf"{row['key']}\.json violates the sample schema"):
        ds[0]


def test_pickle_member_is_never_unpickled(fresh_release, tmp_path):
    import pickle

    from conftest import reseal

    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    payload = pickle.dumps(Evil())
    row = _row(fresh_release, 0)
    _rewrite_shard(fresh_release / row["shard"], extra=[(f"{row['key']}.{ext}", payload) for ext in ("pyd", "pickle")])
    reseal(fresh_release)
    problems = verify_release(fresh_release)
    assert any(f"unexpected member {row['key']}.pyd" in p for p in problems)
    ds = acciturn_data.load(split=None, source=fresh_release)
    [ds[i] for i in range(len(ds))]
    list(ds)
    assert not marker.exists()


def test_verify_passes_on_intact_release(release):
    assert verify_release(release) == []


def test_non_jpeg_crop_is_refused_not_decoded(tmp_path):
    """A .jpg member holding another format is refused: only the JPEG decoder runs on it."""
    from PIL import Image as PILImage

    from acciturn_data.writer import FrameSample, VideoEntry, write_release

    buf = io.BytesIO()
    PILImage.new("RGB", (8, 8)).save(buf, format="JPEG")
    rel = write_release(tmp_path / "r", [VideoEntry("v", "train", "car", frames=[FrameSample(0, buf.getvalue(), np.eye(3))])],
                        name="x", version="0.0.1", build_config={})
    row = _row(rel, 0)
    shard = rel / row["shard"]
    png = io.BytesIO()
    PILImage.new("RGB", (8, 8)).save(png, format="GIF")
    data = bytearray(shard.read_bytes())
    fake = png.getvalue()[: row["jpg_size"]].ljust(row["jpg_size"], b"\0")
    data[row["jpg_offset"]: row["jpg_offset"] + row["jpg_size"]] = fake
    shard.write_bytes(bytes(data))
    from conftest import reseal

    span = bytes(data[row["sample_offset"]: row["sample_offset"] + row["sample_size"]])
    reseal(rel, {(row["key"], "sample_sha256"): hashlib.sha256(span).hexdigest()})
    with pytest.raises(ReleaseError, match=r"v__000000\.jpg is not a JPEG"):
        acciturn_data.load(source=rel)[0]
