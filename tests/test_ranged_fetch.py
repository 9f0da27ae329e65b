"""Ranged fetches of only the selected samples, against a real HTTP server on 127.0.0.1 and the
local Hub stand-in (huggingface_hub's own client): bytes transferred, fallback for servers
without Range support, corrupt and cut ranges, offline use, updates, verify, DataLoader workers."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import acciturn_data
from acciturn_data import ReleaseError
from acciturn_data.loader import AcciTurnDataset
from acciturn_data.ranged import (DOWNLOAD_RECORD, RangeFallbackWarning, Span, held_spans, plan_runs, ranged_bytes,
                                  view_holdings, wants_whole)
from acciturn_data.downloads import download
from acciturn_data.remote import ChecksumError, DownloadError, blob_path
from acciturn_data.testing import make_release
from http_server import FileServer
from acciturn_data.verify import verify_release


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    """50 clips x 10 frames of 128 px textured crops (about 12 KB a sample) in shards of about
    1 MiB, so that every selected clip sits in a shard with several others."""
    return make_release(tmp_path_factory.mktemp("ranged") / "release", videos=50, frames=10, seed=21, image_size=128,
                        textured=True, shard_target_bytes=1 << 20)


@pytest.fixture
def env(tmp_path, monkeypatch):
    monkeypatch.setenv("ACCITURN_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ACCITURN_BACKOFF", "0.01")
    monkeypatch.setenv("ACCITURN_RANGE_GAP", "65536")  # the fixture's clips are ~120 KB; the default gap is 1 MiB
    for var in ("ACCITURN_OFFLINE", "HF_HUB_OFFLINE", "ACCITURN_RANGE_WHOLE", "ACCITURN_RANGE_MAX"):
        monkeypatch.delenv(var, raising=False)
    return tmp_path


def _every(release_dir, step, start=0):
    vids = sorted(set(acciturn_data.open_release(release_dir).index["video_id"].to_pylist()))
    return vids[start::step]


def _selected(release_dir, vids):
    rows = acciturn_data.open_release(release_dir).select(split=None, video_ids=vids)
    return rows, sum(rows["sample_size"].to_pylist())


def _tar_bytes(srv):
    return sum(n for p, n in srv.bytes_served.items() if p.endswith(".tar"))


def _raw(ds):
    return {ds.keys[i]: ds.raw(i) for i in range(len(ds))}


# -- planning ---------------------------------------------------------------------------------

def test_runs_merge_small_gaps_and_stay_under_the_cap():
    spans = [Span(f"k{i}", off, 100, "x") for i, off in enumerate([0, 150, 300, 10_000, 10_150, 50_000])]
    runs = plan_runs(spans, gap=1000, max_run=1_000_000)
    assert [(r.start, r.end) for r in runs] == [(0, 400), (10_000, 10_250), (50_000, 50_100)]
    capped = plan_runs(spans[:3], gap=1000, max_run=250)
    assert [(r.start, r.end) for r in capped] == [(0, 250), (300, 400)]
    assert [(r.start, r.end) for r in plan_runs([Span("big", 0, 5000, "x")], gap=0, max_run=10)] == [(0, 5000)]


def test_most_of_a_shard_selected_means_the_whole_shard(monkeypatch):
    monkeypatch.setenv("ACCITURN_RANGE_GAP", "0")
    spans = [Span(f"k{i}", i * 1000, 900, "x") for i in range(10)]
    assert ranged_bytes(spans) == 9000
    assert wants_whole(spans, 10_000) and not wants_whole(spans[:4], 10_000)


# -- bytes transferred ----------------------------------------------------------------------------

def test_ten_percent_of_clips_cost_at_most_1_2x_their_bytes(env, big):
    vids = _every(big, 10)
    rows, selected = _selected(big, vids)
    with FileServer(big) as srv:
        out = download(srv.url, split=None, video_ids=vids, dest=env / "D")
        served = _tar_bytes(srv)
    assert len(vids) == 5 and served <= 1.2 * selected, (served, selected)
    assert all(p.endswith(".tar") or p in ("manifest.json", "index.parquet", "videos.parquet")
               for p in srv.bytes_served)
    local = acciturn_data.load(split=None, video_ids=vids, source=big)
    view = acciturn_data.load(split=None, video_ids=vids, source=out)
    assert _raw(view) == _raw(local)  # every selected sample, byte for byte, read by the index's offsets
    record = json.loads((out / DOWNLOAD_RECORD).read_text())["files"]
    partial = [rel for rel, info in record.items() if info["held"] == "partial"]
    assert partial and all(set(record[r]["keys"]) <= set(rows["key"].to_pylist()) for r in partial)
    assert verify_release(out) == []
    notes = view_holdings(acciturn_data.open_release(out)).notes
    assert len(notes) == 1 and f"holds {rows.num_rows} of 500 samples" in notes[0]


def test_whole_shards_flag_keeps_whole_shards(env, big):
    rows = acciturn_data.open_release(big).select(split=None, max_cali_err=7)
    manifest = json.loads((big / "manifest.json").read_text())
    sizes = {e["path"]: e["size"] for e in manifest["files"]}
    shards = set(rows["shard"].to_pylist())
    cmd = [sys.executable, "-m", "acciturn_data.cli", "download", "--max-cali-err", "7"]
    with FileServer(big) as srv:
        res = subprocess.run(cmd + [srv.url, "--dest", str(env / "R")], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        ranged = _tar_bytes(srv)
        res = subprocess.run(cmd + [srv.url, "--dest", str(env / "W"), "--whole-shards"], capture_output=True,
                             text=True, timeout=120, env={**os.environ, "ACCITURN_CACHE": str(env / "cache2")})
        assert res.returncode == 0, res.stderr
        whole = _tar_bytes(srv) - ranged
    selected = sum(rows["sample_size"].to_pylist())
    assert 0 < rows.num_rows < 250 and ranged <= 1.2 * selected
    assert whole == sum(sizes[p] for p in shards)  # today's behaviour: every shard holding a selected sample
    assert verify_release(env / "W") == [] and verify_release(env / "R") == []
    out = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "verify", str(env / "R")], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and "a partial download: holds" in out.stdout and "not held" in out.stdout, out.stdout
    record = json.loads((env / "W" / DOWNLOAD_RECORD).read_text())["files"]
    assert {r for r, info in record.items() if info["held"] == "whole" and r.endswith(".tar")} == shards


def test_a_server_without_range_support_falls_back_to_whole_shards_with_a_note(env, big):
    vids = _every(big, 10)
    rows, _ = _selected(big, vids)
    manifest = json.loads((big / "manifest.json").read_text())
    shards = sorted(set(rows["shard"].to_pylist()))
    with FileServer(big) as srv:
        srv.ignore_range = True
        with pytest.warns(RangeFallbackWarning, match="does not serve byte ranges"):
            out = download(srv.url, split=None, video_ids=vids, dest=env / "D")
    for e in manifest["files"]:
        if e["path"] in shards:
            assert hashlib.sha256(blob_path(e["sha256"]).read_bytes()).hexdigest() == e["sha256"]
    record = json.loads((out / DOWNLOAD_RECORD).read_text())["files"]
    assert all(record[s]["held"] == "whole" for s in shards)
    assert verify_release(out) == []


# -- corrupt and cut ranges ---------------------------------------------------------------------

def test_a_corrupted_range_is_rejected_and_fetched_again(env, big):
    vids = _every(big, 10)
    rows, selected = _selected(big, vids)
    shard = rows["shard"][0].as_py()
    with FileServer(big) as srv:
        srv.corrupt_ranges[shard] = 1  # the first ranged answer for this shard has one flipped byte
        out = download(srv.url, split=None, video_ids=vids, dest=env / "D")
        spans = [s for s in srv.range_spans if s[0] == shard]
    assert srv.corrupt_ranges[shard] == 0 and len(spans) >= 2  # the bad answer, then the refetch
    assert verify_release(out) == []
    assert _raw(acciturn_data.load(split=None, video_ids=vids, source=out)) == \
        _raw(acciturn_data.load(split=None, video_ids=vids, source=big))


def test_a_mirror_that_keeps_corrupting_ranges_is_left_for_the_next(env, big, monkeypatch):
    vids = _every(big, 10)
    rows, _ = _selected(big, vids)
    shard = rows["shard"][0].as_py()
    with FileServer(big) as bad, FileServer(big) as good:
        bad.corrupt_ranges[shard] = 1000
        out = download([bad.url, good.url], split=None, video_ids=vids, dest=env / "D")
        assert good.bytes_served[shard] > 0
    assert verify_release(out) == []
    monkeypatch.setenv("ACCITURN_CACHE", str(env / "cache2"))
    with FileServer(big) as bad:  # and with no good mirror: the shard, the sample and both hashes are named
        bad.corrupt_ranges[shard] = 1000
        with pytest.raises(ChecksumError, match=rf"{shard}.*sample clip\d+__\d+ .*expected [0-9a-f]{{64}}, got [0-9a-f]{{64}}"):
            download(bad.url, split=None, video_ids=vids, dest=env / "E")
    spans = [Span(r["key"], r["sample_offset"], r["sample_size"], r["sample_sha256"]) for r in rows.to_pylist()
             if r["shard"] == shard]
    assert 1000 - bad.corrupt_ranges[shard] == 2 * len(plan_runs(spans))  # each run: the answer and one retry
    assert not list((env / "cache2" / "ranged").glob("*/*/held.json"))  # nothing unverified was kept


def test_a_cut_run_resumes_at_the_sample_not_the_shard(env, big, monkeypatch):
    vids = _every(big, 10)
    rows, selected = _selected(big, vids)
    shard = rows["shard"][0].as_py()
    monkeypatch.setenv("ACCITURN_RETRIES", "0")
    monkeypatch.setenv("ACCITURN_RANGE_CONNECTIONS", "1")
    cut = 60_000  # about five samples into the run
    with FileServer(big) as srv:
        srv.cut_after[shard] = cut
        with pytest.raises(DownloadError, match=shard):
            download(srv.url, split=None, video_ids=vids, dest=env / "D")
        first = srv.bytes_served[shard]
        start = [s for s in srv.range_spans if s[0] == shard][0][1]
        out = download(srv.url, split=None, video_ids=vids, dest=env / "D")  # a later call resumes
        second = srv.bytes_served[shard] - first
        resumed = [s for s in srv.range_spans if s[0] == shard][-1]
    spans = [Span(r["key"], r["sample_offset"], r["sample_size"], r["sample_sha256"]) for r in rows.to_pylist()
             if r["shard"] == shard]
    assert start < resumed[1] <= start + cut  # from the first sample not yet verified, not from the shard's start
    assert first + second <= ranged_bytes(spans) + cut, (first, second, ranged_bytes(spans))
    assert verify_release(out) == []


def test_a_corrupt_partial_shard_in_the_cache_is_fetched_again(env, big):
    vids = _every(big, 10)
    rows, _ = _selected(big, vids)
    with FileServer(big) as srv:
        out = download(srv.url, split=None, video_ids=vids, dest=env / "D")
        shard = rows["shard"][0].as_py()
        target = (out / shard).resolve()
        first = next(r for r in rows.to_pylist() if r["shard"] == shard)
        with open(target, "r+b") as f:  # same size: only the bytes tell
            f.seek(first["sample_offset"] + 100)
            byte = f.read(1)
            f.seek(first["sample_offset"] + 100)
            f.write(bytes([byte[0] ^ 0xFF]))
        assert verify_release(out) != []
        before = srv.bytes_served[shard]
        out = download(srv.url, split=None, video_ids=vids, dest=env / "D")  # download re-hashes what it holds
        assert srv.bytes_served[shard] > before
    assert verify_release(out) == []


# -- offline, updates, the Hub --------------------------------------------------------------------

def test_offline_a_partial_download_serves_its_selection_and_names_what_it_lacks(env, big, monkeypatch):
    vids = _every(big, 10)
    with FileServer(big) as srv:
        url = srv.url
        download(url, split=None, video_ids=vids, dest=env / "D")
    monkeypatch.setenv("ACCITURN_OFFLINE", "1")  # the server is gone
    out = download(url, split=None, video_ids=vids[:2], dest=env / "narrower")  # held by the partial shards
    assert verify_release(out) == []
    assert len(list(acciturn_data.load(split=None, video_ids=vids[:2], source=out))) == 20
    with pytest.raises(DownloadError, match=r"offline: .*shards/train-\d+\.tar.*selected samples"):
        download(url, split=None, video_ids=_every(big, 10, start=5), dest=env / "other")


def test_an_update_keeps_what_the_earlier_download_holds(env, big):
    first, second = _every(big, 10), _every(big, 10, start=5)
    with FileServer(big) as srv:
        out = download(srv.url, split=None, video_ids=first, dest=env / "D")
        before = _tar_bytes(srv)
        out = download(srv.url, split=None, video_ids=second, dest=env / "D")
        added = _tar_bytes(srv) - before
    _, second_bytes = _selected(big, second)
    assert added <= 1.2 * second_bytes  # the earlier samples came from the cache
    assert verify_release(out) == []
    for vids in (first, second):
        assert _raw(acciturn_data.load(split=None, video_ids=vids, source=out)) == \
            _raw(acciturn_data.load(split=None, video_ids=vids, source=big))


def test_hf_source_fetches_ranges_through_the_hub_client(env, big, monkeypatch):
    vids = _every(big, 10)
    rows, selected = _selected(big, vids)
    with FileServer(big, hf_repo="acciturn/cars", revisions=("main", "v0.0.1")) as srv:
        monkeypatch.setenv("HF_ENDPOINT", srv.url)
        monkeypatch.setenv("HF_HOME", str(env / "hf-home"))
        out = download("hf://datasets/acciturn/cars@v0.0.1", split=None, video_ids=vids, dest=env / "D")
        served = _tar_bytes(srv)
        assert srv.range_spans and all(p.startswith("shards/") for p, _, _ in srv.range_spans)
    assert served <= 1.2 * selected, (served, selected)
    assert verify_release(out) == []
    assert len(list(acciturn_data.load(split=None, video_ids=vids, source=out))) == rows.num_rows


# -- streaming with DataLoader workers ------------------------------------------------------------

def _key(sample):
    return sample["key"]


def test_streaming_a_remote_selection_with_two_workers_sees_every_sample_once(env, big):
    torch = pytest.importorskip("torch")
    vids = _every(big, 10)
    rows, selected = _selected(big, vids)
    with FileServer(big) as srv:
        release = acciturn_data.open_release(srv.url)
        chosen = release.select(split=None, video_ids=vids)
        release.files.select(chosen)  # what load(source=URL) does for a remote source
        ds = AcciTurnDataset(release, chosen, transform=_key)
        loader = torch.utils.data.DataLoader(ds.stream(), num_workers=2, batch_size=None,
                                             multiprocessing_context="fork")
        keys = list(loader)
        served = _tar_bytes(srv)
    assert sorted(keys) == sorted(rows["key"].to_pylist()) and len(keys) == len(set(keys))
    assert served <= 1.2 * selected, (served, selected)  # the two workers fetched each partial shard once
    assert all(held_spans(p) is not None for p in (env / "cache" / "ranged").glob("*/*/*") if p.name != "held.json")


def test_load_from_a_url_fetches_only_the_selection(env, big):
    vids = _every(big, 10)
    rows, selected = _selected(big, vids)
    with FileServer(big) as srv:
        ds = acciturn_data.load(split=None, video_ids=vids, source=srv.url)
        assert len(list(ds)) == rows.num_rows
        assert _tar_bytes(srv) <= 1.2 * selected
