"""Downloads that degrade gracefully, against real HTTP servers on 127.0.0.1: mirror fallback on
a bad checksum, size limits and total deadlines, atomic and race-free updates of ``--dest``,
nothing of the user's touched, read-only caches and corrupt cached blobs."""

import hashlib
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

import acciturn_data
from acciturn_data import ReleaseError
from acciturn_data.downloads import download
from acciturn_data.remote import ChecksumError, DownloadError, blob_path, fetch_urls
from acciturn_data.testing import make_release
from helpers import manifest_entry, read_manifest
from http_server import FileServer


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "acciturn_data.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


# -- mirrors, limits, deadlines --------------------------------------------------------------

def test_checksum_failure_on_one_mirror_tries_the_next(env, rel):
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as bad, FileServer(rel) as good:
        bad.corrupt.add(shard)
        path = fetch_urls([f"{bad.url}/{shard}", f"{good.url}/{shard}"], e["sha256"], e["size"], name=shard)
        assert bad.bytes_served[shard] == e["size"] and good.bytes_served[shard] == e["size"]
    assert _sha(path) == e["sha256"]


def test_no_intact_mirror_names_every_hash(env, rel):
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as a, FileServer(rel) as b:
        a.corrupt.add(shard)
        b.corrupt.add(shard)
        with pytest.raises(ChecksumError) as exc:
            fetch_urls([f"{a.url}/{shard}", f"{b.url}/{shard}"], e["sha256"], e["size"], name=shard)
    msg = str(exc.value)
    assert a.url in msg and b.url in msg and msg.count("sha256 mismatch") == 2
    assert not blob_path(e["sha256"]).exists()


def test_slow_server_ends_at_the_transfer_deadline(env, rel, monkeypatch):
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    monkeypatch.setenv("ACCITURN_DEADLINE", "1.5")
    monkeypatch.setenv("ACCITURN_MIN_RATE", "1e12")
    with FileServer(rel) as slow:
        slow.trickle[shard] = 300  # bytes per second
        t0 = time.monotonic()
        with pytest.raises(DownloadError, match="deadline"):
            fetch_urls([f"{slow.url}/{shard}"], e["sha256"], e["size"], name=shard, retries=0)
        elapsed = time.monotonic() - t0
    assert elapsed < 6, elapsed
    partial = env / "cache" / "partial" / f"{e['sha256']}.partial"
    assert 0 < partial.stat().st_size < e["size"]  # kept: a later call resumes it


def test_slow_mirror_is_left_for_the_next(env, rel, monkeypatch):
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    monkeypatch.setenv("ACCITURN_DEADLINE", "1.0")
    monkeypatch.setenv("ACCITURN_MIN_RATE", "1e12")
    with FileServer(rel) as slow, FileServer(rel) as good:
        slow.trickle[shard] = 300
        t0 = time.monotonic()
        path = fetch_urls([f"{slow.url}/{shard}", f"{good.url}/{shard}"], e["sha256"], e["size"], name=shard)
        elapsed = time.monotonic() - t0
        assert 0 < slow.bytes_served[shard] < e["size"]
        assert good.bytes_served[shard] < e["size"]  # it resumed what the slow mirror had sent
    assert _sha(path) == e["sha256"]
    assert elapsed < 5, elapsed


def test_slow_manifest_ends_at_the_deadline(env, rel, monkeypatch):
    monkeypatch.setenv("ACCITURN_DEADLINE", "1.5")
    monkeypatch.setenv("ACCITURN_RETRIES", "0")
    with FileServer(rel) as slow:
        slow.trickle["manifest.json"] = 300
        t0 = time.monotonic()
        with pytest.raises(DownloadError, match="manifest.json.*deadline"):
            acciturn_data.open_release(slow.url)
    assert time.monotonic() - t0 < 6


def test_endless_manifest_is_cut_at_the_size_limit(env, rel):
    with FileServer(rel) as srv:
        srv.endless.add("manifest.json")
        t0 = time.monotonic()
        with pytest.raises(DownloadError, match=f"more than the {16 << 20} bytes allowed"):
            acciturn_data.open_release(srv.url)
        assert srv.bytes_served["manifest.json"] < 64 << 20
    assert time.monotonic() - t0 < 20


def test_index_longer_than_listed_is_cut(env, rel):
    size = manifest_entry(rel, "index.parquet")["size"]
    with FileServer(rel) as srv:
        srv.endless.add("index.parquet")
        with pytest.raises(DownloadError, match=f"index.parquet.*more than the {size} bytes allowed"):
            acciturn_data.open_release(srv.url)


def test_index_listed_over_the_limit_is_refused_before_fetching(env, rel):
    manifest = read_manifest(rel)
    for e in manifest["files"]:
        if e["path"] == "index.parquet":
            e["size"] = 1 << 40
    (rel / "manifest.json").write_text(json.dumps(manifest))
    with FileServer(rel) as srv:
        with pytest.raises(ReleaseError, match=r"index.parquet is 1099511627776 bytes, more than the limit"):
            acciturn_data.open_release(srv.url)
        assert srv.bytes_served["index.parquet"] == 0


# -- --dest: never someone else's files, atomic updates, concurrent downloaders -----------------

@pytest.mark.parametrize("content", ["user files", "a release of its own"])
def test_dest_holding_what_we_did_not_write_is_refused(env, rel, content):
    dest = env / "D"
    if content == "user files":
        dest.mkdir()
        (dest / "notes.txt").write_text("mine")
        (dest / "index.parquet").write_bytes(b"my own parquet")
    else:
        make_release(dest, videos=3, frames=4, seed=2)
    before = {p.relative_to(dest): (p.is_symlink(), p.read_bytes()) for p in dest.rglob("*") if p.is_file()}
    with FileServer(rel) as srv:
        proc = _cli("download", srv.url, "--dest", str(dest))
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, out + err
    assert len(err.strip().splitlines()) == 1 and str(dest) in err and "Traceback" not in err
    after = {p.relative_to(dest): (p.is_symlink(), p.read_bytes()) for p in dest.rglob("*") if p.is_file()}
    assert after == before
    assert [p.name for p in dest.parent.iterdir() if p.name.startswith(".D.")] == []


@pytest.fixture
def two_versions(tmp_path):
    v1 = make_release(tmp_path / "v1", videos=8, frames=10, seed=11, shard_target_bytes=1, version="0.0.1")
    v2 = make_release(tmp_path / "v2", videos=8, frames=10, seed=12, shard_target_bytes=1, version="0.0.2")
    return v1, v2


def test_update_of_an_existing_dest_is_atomic(env, two_versions):
    v1, v2 = two_versions
    dest = env / "D"
    with FileServer(v1) as srv:
        download(srv.url, split="train", dest=dest)
    seen, errors, done = [], [], threading.Event()

    def reader():
        while not done.is_set():
            try:
                seen.append(acciturn_data.open_release(dest).version)
            except Exception as exc:  # noqa: BLE001 - every failure counts
                errors.append(repr(exc))

    thread = threading.Thread(target=reader)
    with FileServer(v2) as srv:
        slow = [e["path"] for e in read_manifest(v2)["files"] if e["path"].startswith("shards/train")][-1]
        srv.trickle[slow] = max(1, manifest_entry(v2, slow)["size"])  # about one second for that shard
        thread.start()
        try:
            download(srv.url, split="train", dest=dest)
        finally:
            time.sleep(0.2)
            done.set()
            thread.join()
    assert errors == [] and "0.0.1" in seen
    assert acciturn_data.open_release(dest).version == "0.0.2"
    assert len(list(acciturn_data.load("train", source=dest))) == len(acciturn_data.load("train", source=v2))


def test_a_killed_update_leaves_the_old_release(env, two_versions):
    v1, v2 = two_versions
    dest = env / "D"
    with FileServer(v1) as srv:
        download(srv.url, split="train", dest=dest)
    with FileServer(v2) as srv:
        slow = [e["path"] for e in read_manifest(v2)["files"] if e["path"].startswith("shards/train")][-1]
        srv.trickle[slow] = 200
        proc = _cli("download", srv.url, "--split", "train", "--dest", str(dest))
        deadline = time.monotonic() + 60
        while srv.bytes_served[slow] == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    release = acciturn_data.open_release(dest)
    assert release.version == "0.0.1"
    assert len(list(acciturn_data.load("train", source=dest))) == len(acciturn_data.load("train", source=v1))
    with FileServer(v2) as srv:  # and the next download completes the update
        download(srv.url, split="train", dest=dest)
    assert acciturn_data.open_release(dest).version == "0.0.2"
    assert [p.name for p in dest.parent.iterdir() if p.name.startswith(".D.")] == []


def _download_at_once(url, dest, barrier, q):
    barrier.wait()
    try:
        download(url, split=None, dest=dest)
        q.put("ok")
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        q.put(f"{type(exc).__name__}: {exc}")


def test_concurrent_downloaders_into_one_dest(env, rel):
    ctx = mp.get_context("fork")  # forked from this process: all four start within milliseconds
    with FileServer(rel) as srv:
        for trial in range(4):
            dest = env / f"D{trial}"
            if trial % 2:  # odd trials update an existing download
                download(srv.url, split="test", dest=dest)
            barrier, q = ctx.Barrier(4), ctx.Queue()
            procs = [ctx.Process(target=_download_at_once, args=(srv.url, dest, barrier, q)) for _ in range(4)]
            for p in procs:
                p.start()
            results = [q.get(timeout=120) for _ in procs]
            for p in procs:
                p.join(60)
            assert results == ["ok"] * 4, (trial, results)
            assert all(p.exitcode == 0 for p in procs)
            ds = acciturn_data.load(split=None, source=dest)
            assert len(list(ds)) == len(acciturn_data.load(split=None, source=rel))
            assert [p.name for p in env.iterdir() if p.name.startswith(f".D{trial}.")] == []


# -- the cache: read-only, corrupt ---------------------------------------------------------------

@contextmanager
def _read_only(folder):
    """Make ``folder`` unwritable, also for root (immutable attribute), and restore it after."""
    paths = [folder] + [p for p in Path(folder).rglob("*") if not p.is_symlink()]
    if os.geteuid() == 0:
        res = subprocess.run(["chattr", "+i", *map(str, paths)], capture_output=True, text=True)
        if res.returncode:
            subprocess.run(["chattr", "-i", *map(str, paths)], capture_output=True)
            pytest.skip(f"cannot make a folder read-only as root here ({res.stderr.strip()})")
        try:
            yield
        finally:
            subprocess.run(["chattr", "-i", *map(str, paths)], check=True)
    else:
        modes = {p: p.stat().st_mode for p in paths}
        for p in paths:
            p.chmod(modes[p] & ~0o222)
        try:
            yield
        finally:
            for p in reversed(paths):
                p.chmod(modes[p])


def test_a_full_read_only_cache_works_online(env, rel):
    with FileServer(rel) as srv:
        default = download(srv.url, split=None)
        keys = sorted(s["key"] for s in acciturn_data.load(split=None, source=srv.url))
        served = sum(srv.bytes_served.values())
        with _read_only(env / "cache"):
            with pytest.raises(OSError):
                (env / "cache" / "probe").write_text("x")
            assert sorted(s["key"] for s in acciturn_data.load(split=None, source=srv.url)) == keys
            assert download(srv.url, split=None) == default  # already complete: nothing written
            other = download(srv.url, split="train", dest=env / "elsewhere")
            assert len(list(acciturn_data.load("train", source=other))) > 0
        # online, but nothing came from the server except the manifest, once per call
        assert sum(srv.bytes_served.values()) - served == 3 * (rel / "manifest.json").stat().st_size


def _corrupt(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_corrupt_cached_blob_is_fetched_again(env, rel):
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as srv:
        keys = sorted(s["key"] for s in acciturn_data.load(split=None, source=srv.url))
        blob = blob_path(e["sha256"])
        _corrupt(blob)  # same size: only the bytes tell
        before = srv.bytes_served[shard]
        ds = acciturn_data.load(split=None, source=srv.url)
        assert sorted(s["key"] for s in ds) == keys  # streaming
        assert srv.bytes_served[shard] - before == e["size"]
        assert _sha(blob) == e["sha256"]
        _corrupt(blob)
        ds = acciturn_data.load(split=None, source=srv.url)
        assert sorted(ds[i]["key"] for i in range(len(ds))) == keys  # map-style
        assert _sha(blob) == e["sha256"]
        blob.write_bytes(blob.read_bytes()[:100])  # truncated: the size tells at once
        assert len(list(acciturn_data.load(split=None, source=srv.url))) == len(keys)
        _corrupt(blob)
        out = download(srv.url, split=None, dest=env / "D")  # download re-hashes what the cache holds
        assert _sha(out / shard) == e["sha256"]


def test_a_descriptor_in_use_survives_the_repair_of_its_shard(env, rel):
    """A thread still reading through a shard's descriptor when another thread repairs the shard
    keeps reading the file it opened: the descriptor is neither closed nor its number reused."""
    shard = "shards/train-000000.tar"
    e = manifest_entry(rel, shard)
    with FileServer(rel) as srv:
        ds = acciturn_data.load(split=None, source=srv.url)
        fd = ds._fd(shard)  # as held by a read-ahead thread
        blob = blob_path(e["sha256"])
        middle = e["size"] // 2  # the byte _corrupt flips
        i = next(j for j in range(len(ds)) if ds._shard[j] == shard
                 and ds._span[0][j] <= middle < ds._span[0][j] + ds._span[1][j])
        key = ds[i]["key"]
        inode = os.fstat(fd).st_ino
        _corrupt(blob)
        assert ds[i]["key"] == key  # the corruption is found and the shard fetched again
        assert _sha(blob) == e["sha256"] and os.stat(blob).st_ino != inode
        assert os.fstat(fd).st_ino == inode  # still open, still the file it was opened on
        assert len(os.pread(fd, 512, 0)) == 512
        assert ds._fd(shard) != fd


# -- concurrent downloads of different clips of one shard into one --dest -----------------------

def _download_clip(url, dest, video_id, cache, barrier, q):
    os.environ["ACCITURN_CACHE"] = str(cache)
    barrier.wait()
    try:
        download(url, split=None, video_ids=[video_id], dest=dest)
        q.put("ok")
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        q.put(f"{type(exc).__name__}: {exc}")


def test_concurrent_downloads_of_clips_of_one_shard_keep_both(env, tmp_path, monkeypatch):
    rel = make_release(tmp_path / "one-shard", videos=6, frames=6, seed=13, splits=["train"] * 6,
                       shard_target_bytes=1 << 20)
    index = acciturn_data.open_release(rel).index
    shards = set(index["shard"].to_pylist())
    assert len(shards) == 1  # every clip in one shard
    shard = shards.pop()
    x, y = "clip0001", "clip0004"
    want = sorted(k for k, v in zip(index["key"].to_pylist(), index["video_id"].to_pylist()) if v in (x, y))
    monkeypatch.setenv("ACCITURN_RANGE_GAP", "0")  # a run per sample: both clips together stay a partial shard
    ctx = mp.get_context("fork")
    with FileServer(rel) as srv:
        srv.trickle[shard] = 10_000  # a few tenths of a second per sample: the two downloads overlap
        for trial in range(4):  # each with a cache of its own, so that both fetch over the network
            dest = env / f"D{trial}"
            barrier, q = ctx.Barrier(2), ctx.Queue()
            procs = [ctx.Process(target=_download_clip, args=(srv.url, dest, vid, env / f"cache{trial}", barrier, q))
                     for vid in (x, y)]
            for p in procs:
                p.start()
            results = [q.get(timeout=120) for _ in procs]
            for p in procs:
                p.join(60)
            assert results == ["ok", "ok"], (trial, results)
            ds = acciturn_data.load(split=None, video_ids=[x, y], source=dest)
            assert sorted(ds[i]["key"] for i in range(len(ds))) == want, trial  # every sample read and checked
            assert srv.bytes_served[shard] > 0
            held = json.loads((dest / "download.json").read_text())["files"][shard]
            assert held["held"] == "whole" or sorted(held["keys"]) == want, (trial, held)


# -- a local release folder as the source --------------------------------------------------------

def _tree(folder):
    return sorted(p.relative_to(folder).as_posix() for p in Path(folder).rglob("*")) if Path(folder).exists() else None


@pytest.mark.parametrize("dest", [None, "D"])
def test_download_from_a_local_release_folder(env, rel, cli, dest):
    args = ["download", str(rel), "--split", "train", "--max-cali-err", "7"]
    if dest:
        args += ["--dest", str(env / dest)]
    rc, out, err = cli(*args)
    assert rc == 0, err
    folder = env / dest if dest else env / "cache" / "releases" / "acciturn-fixture" / "0.0.1"
    assert str(folder) in out
    want = acciturn_data.load("train", max_cali_err=7, source=rel)
    got = acciturn_data.load("train", max_cali_err=7, source=folder)
    assert sorted(got.keys) == sorted(want.keys) and len(want) > 0
    assert [s["key"] for s in got] == [s["key"] for s in want]  # every sample read and checked
    assert all(os.path.realpath(p).startswith(str(env / "cache")) for p in folder.rglob("*") if p.is_symlink())
    rc, out, err = cli("verify", str(folder))
    assert rc == 0, err


def test_a_failed_download_leaves_nothing_behind(env, rel, cli):
    shard = next(e["path"] for e in read_manifest(rel)["files"] if e["path"].startswith("shards/train"))
    (rel / shard).write_bytes(b"\0" * manifest_entry(rel, shard)["size"])  # same size, other bytes
    for dest in (None, env / "D"):
        before = _tree(env / "cache")
        args = ["download", str(rel), "--split", "train"] + (["--dest", str(dest)] if dest else [])
        rc, out, err = cli(*args)
        assert rc == 2 and shard in err and "\n" not in err, err
        assert dest is None or not dest.exists()
        assert not (env / "cache" / "releases").exists()
        new = [p for p in _tree(env / "cache") or [] if p not in (before or [])]
        assert not [p for p in new if p.startswith("partial/")], new  # nothing verified: nothing kept


# -- sizes in the manifest beyond the limits ------------------------------------------------------

@pytest.mark.parametrize("size", [1 << 40, 1 << 62])
def test_shard_listed_over_the_limit_is_refused_before_creating_files(env, rel, size):
    manifest = read_manifest(rel)
    shard = next(e for e in manifest["files"] if e["path"].startswith("shards/train"))
    shard["size"] = size
    (rel / "manifest.json").write_text(json.dumps(manifest))
    with FileServer(rel) as srv:
        for whole in (False, True):
            with pytest.raises(DownloadError, match=rf"{shard['path']} is {size} bytes, more than the limit"):
                download(srv.url, split="train", dest=env / "D", whole_shards=whole)
        assert srv.bytes_served[shard["path"]] == 0
    assert not (env / "D").exists()
    assert not [p for p in (env / "cache").rglob("*") if p.is_file() and p.stat().st_size > (1 << 30)]
    assert not list((env / "cache").glob("ranged/*/*"))


# -- messages --------------------------------------------------------------------------------------

class _Redirect(threading.Thread):
    """An HTTP server on 127.0.0.1 answering every GET with a redirect to ``location``."""

    def __init__(self, location):
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):
                self.send_response(302)
                self.send_header("Location", location)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args):
                pass

        super().__init__(daemon=True)
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def run(self):
        self.httpd.serve_forever()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_download_errors_keep_the_reason_in_the_one_line(env, cli):
    with _Redirect("file:///etc/passwd") as srv:
        rc, out, err = cli("download", srv.url, "--dest", str(env / "D"))
    assert rc == 2 and "\n" not in err, err
    assert "cannot fetch manifest.json" in err and "file:///etc/passwd" in err and "not allowed" in err, err
    assert "more line(s)" not in err
    assert not (env / "D").exists()


def test_a_several_line_error_keeps_its_reason_on_the_cli_line():
    from acciturn_data.cli import _one_line

    exc = DownloadError("S: cannot fetch manifest.json:\n  u1: HTTPError: refused\n  u2: URLError: down")
    assert _one_line(exc) == "S: cannot fetch manifest.json: u1: HTTPError: refused (and 1 more line(s); --debug shows all)"
    assert _one_line(DownloadError("one line")) == "one line"
