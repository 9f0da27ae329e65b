"""Downloads against a real HTTP server on 127.0.0.1 (and huggingface_hub's real client)."""

import hashlib
import json
import multiprocessing as mp
import os
import socket
import time
from pathlib import Path

import pytest

import acciturn_data
from acciturn_data import ReleaseError
from acciturn_data.remote import ChecksumError, DownloadError, blob_path, fetch_urls
from acciturn_data.testing import make_release
from helpers import manifest_entry, read_manifest
from http_server import FileServer


def _free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_full_download_and_load(env, rel):
    with FileServer(rel) as srv:
        ds = acciturn_data.load(split=None, source=srv.url)
        keys = [s["key"] for s in ds]
    local = acciturn_data.load(split=None, source=rel)
    assert sorted(keys) == sorted(local.keys)
    for e in read_manifest(rel)["files"]:
        if e["role"] == "shard":
            blob = blob_path(e["sha256"])
            assert hashlib.sha256(blob.read_bytes()).hexdigest() == e["sha256"]


def test_only_needed_shards_are_fetched(env, rel):
    with FileServer(rel) as srv:
        out = acciturn_data.download(srv.url, split="train", max_cali_err=7)
        wanted = set(acciturn_data.load("train", max_cali_err=7, source=rel).shards)
        fetched = {p for p, n in srv.bytes_served.items() if p.endswith(".tar") and n}
    assert fetched == wanted and len(wanted) < sum(e["role"] == "shard" for e in read_manifest(rel)["files"])
    ds = acciturn_data.load("train", max_cali_err=7, source=out)  # the local view, no network
    assert len(list(ds)) == len(ds) > 0
    with pytest.raises(ReleaseError, match="missing|does not hold"):
        list(acciturn_data.load("test", source=out))


def test_cut_transfer_is_resumed_with_range(env, rel):
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as srv:
        srv.cut_after[shard] = e["size"] // 2
        path = fetch_urls([f"{srv.url}/{shard}"], e["sha256"], e["size"], name=shard)
        assert (shard, e["size"] // 2) in srv.range_requests
        assert srv.bytes_served[shard] == e["size"]  # the cut half was not fetched again
    assert hashlib.sha256(path.read_bytes()).hexdigest() == e["sha256"]


def test_server_without_range_support_restarts_cleanly(env, rel):
    shard = "shards/train-000002.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as srv:
        srv.ignore_range = True
        srv.cut_after[shard] = 2000
        path = fetch_urls([f"{srv.url}/{shard}"], e["sha256"], e["size"], name=shard)
        assert srv.bytes_served[shard] == 2000 + e["size"]
    assert hashlib.sha256(path.read_bytes()).hexdigest() == e["sha256"]


def test_interrupted_download_resumes_in_a_later_call(env, rel):
    shard = "shards/train-000001.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as srv:
        srv.cut_after[shard] = 3000
        with pytest.raises(DownloadError):
            fetch_urls([f"{srv.url}/{shard}"], e["sha256"], e["size"], name=shard, retries=0)
        first = srv.bytes_served[shard]
        path = fetch_urls([f"{srv.url}/{shard}"], e["sha256"], e["size"], name=shard)
        second = srv.bytes_served[shard] - first
    assert first == 3000 and second == e["size"] - 3000
    assert hashlib.sha256(path.read_bytes()).hexdigest() == e["sha256"]


def test_corrupted_body_is_rejected(env, rel):
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as srv:
        srv.corrupt.add(shard)
        with pytest.raises(ChecksumError) as exc:
            fetch_urls([f"{srv.url}/{shard}"], e["sha256"], e["size"], name=shard)
    msg = str(exc.value)
    assert shard in msg and e["sha256"] in msg and "got " in msg
    assert not blob_path(e["sha256"]).exists()
    assert not list((env / "cache" / "partial").glob("*.partial"))


def test_dead_first_mirror_falls_back(env, rel):
    dead = f"http://127.0.0.1:{_free_port()}"
    with FileServer(rel) as broken, FileServer(rel) as good:
        broken.status.update({e["path"]: 503 for e in read_manifest(rel)["files"]} | {"manifest.json": 503})
        ds = acciturn_data.load(split=None, source=[dead, broken.url, good.url])
        assert len(list(ds)) == len(ds)
        assert broken.requests["manifest.json"] == 1 + 4  # first try plus the retries
        assert sum(good.bytes_served.values()) > 0


def _race(url, shard, sha, size, cache, q):
    os.environ["ACCITURN_CACHE"] = cache
    q.put(str(fetch_urls([f"{url}/{shard}"], sha, size, name=shard, progress=False)))


def test_two_concurrent_downloaders_fetch_once(env, rel):
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as srv:
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        procs = [ctx.Process(target=_race, args=(srv.url, shard, e["sha256"], e["size"], str(env / "cache"), q))
                 for _ in range(2)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(60)
        paths = {q.get(timeout=5), q.get(timeout=5)}
        assert srv.bytes_served[shard] == e["size"]
    assert len(paths) == 1 and all(p.exitcode == 0 for p in procs)
    assert len(list((env / "cache" / "blobs").rglob(e["sha256"]))) == 1


def test_offline_mode_uses_the_cache(env, rel, monkeypatch):
    with FileServer(rel) as srv:
        url = srv.url
        keys = [s["key"] for s in acciturn_data.load("train", source=url)]
    monkeypatch.setenv("ACCITURN_OFFLINE", "1")
    assert [s["key"] for s in acciturn_data.load("train", source=url)] == keys  # server is gone
    with pytest.raises(DownloadError, match=r"offline: .*shards/test-"):
        list(acciturn_data.load("test", source=url))
    monkeypatch.setenv("ACCITURN_CACHE", str(env / "empty-cache"))
    with pytest.raises(DownloadError, match="offline: no cached manifest.json"):
        acciturn_data.load("train", source=url)


def test_hf_source_through_the_hub_client(env, rel, monkeypatch):
    with FileServer(rel, hf_repo="acciturn/cars", revisions=("main", "v0.0.1")) as srv:
        monkeypatch.setenv("HF_ENDPOINT", srv.url)
        monkeypatch.setenv("HF_HOME", str(env / "hf-home"))
        ds = acciturn_data.load(split=None, source="hf://datasets/acciturn/cars@v0.0.1")
        assert sorted(s["key"] for s in ds) == sorted(acciturn_data.load(split=None, source=rel).keys)
        ds2 = acciturn_data.load("train", source="hf://datasets/acciturn/cars", version="0.0.1")
        assert len(list(ds2)) == len(ds2)
        with pytest.raises(ReleaseError, match="cannot fetch manifest.json"):
            acciturn_data.load(source="hf://datasets/acciturn/cars@v9.9.9")


# -- the Hub's whole-file fetches under the same limits as the mirrors' ----------------------------

@pytest.fixture
def hub(env, rel, monkeypatch):
    """The local Hub stand-in serving ``rel`` as acciturn/cars (revision main)."""
    with FileServer(rel, hf_repo="acciturn/cars") as srv:
        monkeypatch.setenv("HF_ENDPOINT", srv.url)
        monkeypatch.setenv("HF_HOME", str(env / "hf-home"))
        yield srv


def test_hf_index_longer_than_listed_is_cut(env, rel, hub):
    size = manifest_entry(rel, "index.parquet")["size"]
    hub.endless.add("index.parquet")
    t0 = time.monotonic()
    with pytest.raises(DownloadError, match=f"index.parquet.*more than the {size} bytes allowed"):
        acciturn_data.open_release("hf://datasets/acciturn/cars")
    assert time.monotonic() - t0 < 20
    assert not [p for p in env.rglob("*") if p.is_file() and p.stat().st_size > 4 * size + (1 << 20)]


def test_endless_hf_manifest_is_cut_at_the_size_limit(env, hub, monkeypatch):
    monkeypatch.setenv("ACCITURN_MAX_MANIFEST_BYTES", str(1 << 20))
    hub.endless.add("manifest.json")
    with pytest.raises(DownloadError, match=f"manifest.json.*more than the {1 << 20} bytes allowed"):
        acciturn_data.open_release("hf://datasets/acciturn/cars")


def test_trickled_hf_index_ends_at_the_deadline(env, hub, monkeypatch):
    monkeypatch.setenv("ACCITURN_DEADLINE", "1.5")
    monkeypatch.setenv("ACCITURN_MIN_RATE", "1e12")
    monkeypatch.setenv("ACCITURN_RETRIES", "0")
    hub.trickle["index.parquet"] = 300  # bytes per second
    t0 = time.monotonic()
    with pytest.raises(DownloadError, match="index.parquet.*deadline"):
        acciturn_data.open_release("hf://datasets/acciturn/cars")
    assert time.monotonic() - t0 < 6
