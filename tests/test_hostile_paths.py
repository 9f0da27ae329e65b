"""Paths from a release or a mirror never leave their folder: a manifest and index naming
``../../victim/file`` or an absolute path, against download, publish --dry-run, the loader and
verify, with a real HTTP server on 127.0.0.1 playing the hostile mirror."""

import hashlib
import json

import pyarrow.parquet as pq
import pytest

import acciturn_data
from acciturn_data import ReleaseError
from acciturn_data.format import UnsafePathError, check_rel_path, join_inside
from acciturn_data.schema import schema_errors
from acciturn_data.testing import make_release
from helpers import run_cli
from http_server import FileServer
from acciturn_data.verify import verify_release

SHARD = "shards/train-000000.tar"
PRECIOUS = b"precious user data, not ours\n"


def _sha(data):
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(params=["dotdot", "absolute"])
def hostile(request, tmp_path):
    """A release in tmp/srv/release whose manifest and index name the shard by a path that, joined
    to a folder two levels below tmp, reaches tmp/victim/file; and that victim file."""
    victim = tmp_path / "victim" / "file"
    victim.parent.mkdir()
    victim.write_bytes(PRECIOUS)
    bad = "../../victim/file" if request.param == "dotdot" else str(victim)
    root = make_release(tmp_path / "srv" / "release", videos=3, frames=4, seed=7)
    table = pq.read_table(root / "index.parquet")
    rows = table.to_pylist()
    for row in rows:
        if row["shard"] == SHARD:
            row["shard"] = bad
    pq.write_table(table.from_pylist(rows, schema=table.schema), root / "index.parquet")
    manifest = json.loads((root / "manifest.json").read_text())
    for entry in manifest["files"]:
        if entry["path"] == SHARD:
            entry["path"] = bad
        if entry["path"] == "index.parquet":
            data = (root / "index.parquet").read_bytes()
            entry.update(size=len(data), sha256=_sha(data))
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True))
    shard_bytes = (root / SHARD).read_bytes()
    return {"root": root, "bad": bad, "victim": victim, "inode": victim.stat().st_ino, "shard": shard_bytes,
            "tmp": tmp_path}


def _intact(h):
    victim = h["victim"]
    assert not victim.is_symlink() and victim.is_file()
    assert victim.read_bytes() == PRECIOUS and victim.stat().st_ino == h["inode"]


def _one_line_error(res, bad):
    assert res.returncode == 2, res.stdout + res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert bad in res.stderr and "unsafe path" in res.stderr


def test_download_never_writes_outside_dest(hostile):
    h = hostile
    dest = h["tmp"] / "dl" / "D"
    with FileServer(h["root"]) as srv:
        # the hostile mirror answers the escaping URL with the shard's bytes (their sha256 is listed)
        srv.extra[h["bad"]] = srv.extra[h["bad"].lstrip("/")] = h["shard"]  # the server folds a leading '//'
        res = run_cli("download", srv.url, "--dest", str(dest), env={"ACCITURN_CACHE": str(h["tmp"] / "cache")})
    _one_line_error(res, h["bad"])
    _intact(h)
    assert not dest.exists()


def test_publish_dry_run_never_deletes_outside(hostile):
    h = hostile
    out = h["tmp"] / "pub" / "staged"
    res = run_cli("publish", str(h["root"]), "--repo", "acciturn/hostile", "--dry-run", "--out", str(out))
    _one_line_error(res, h["bad"])
    _intact(h)


def test_publish_stage_checks_paths_again(hostile, tmp_path, monkeypatch):
    """Staging joins every path inside its folder itself, not only through the manifest check
    of the open (here the opened manifest is edited afterwards)."""
    from acciturn_data import publish as pub

    h = hostile
    good = make_release(tmp_path / "good" / "release", videos=3, frames=4, seed=7)
    release = acciturn_data.open_release(good)
    for entry in release.manifest["files"]:
        if entry["path"] == SHARD:
            entry["path"] = h["bad"]
    monkeypatch.setattr(pub, "open_release", lambda source: release)
    with pytest.raises(ReleaseError, match="unsafe path"):
        pub.stage(good, "acciturn/hostile", h["tmp"] / "pub" / "staged")
    _intact(h)


def test_loader_never_reads_outside(hostile):
    h = hostile
    with pytest.raises(ReleaseError) as exc:
        ds = acciturn_data.load(split=None, source=h["root"])
        list(ds)
    assert h["bad"] in str(exc.value) and "unsafe path" in str(exc.value)
    _intact(h)


def test_verify_names_the_bad_path(hostile):
    h = hostile
    problems = verify_release(h["root"])
    assert any(h["bad"] in p and "unsafe path" in p for p in problems), problems
    _intact(h)
    res = run_cli("verify", str(h["root"]))
    assert res.returncode != 0 and h["bad"] in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize("bad", ["../x.tar", "shards/../../x.tar", "/etc/passwd", "shards\\x.tar", "C:/x.tar",
                                 "c:x.tar", "./index.parquet", "shards//x.tar", "shards/", "", ".hidden",
                                 "shards/-rf", "a\nb", "index.parquet\n", "shards/\u00e9.tar"])
def test_unsafe_paths_are_refused_by_the_check_and_the_schema(bad, release):
    with pytest.raises(UnsafePathError, match="unsafe path"):
        check_rel_path(bad, "manifest.json")
    manifest = json.loads((release / "manifest.json").read_text())
    manifest["files"][0]["path"] = bad
    if not bad.endswith("\n"):  # JSON Schema's '$' lets a final newline through; the code check does not
        assert schema_errors("manifest", manifest), bad


@pytest.mark.parametrize("good", ["index.parquet", "shards/train-000000.tar", "reports/qa_v1.2.json", "_x/y-z"])
def test_release_paths_pass(good, release):
    assert check_rel_path(good, "m") == good
    manifest = json.loads((release / "manifest.json").read_text())
    manifest["files"][0]["path"] = good
    assert not schema_errors("manifest", manifest)


def test_symlinked_folder_leading_out_is_refused(tmp_path):
    """A release folder whose shards/ is a symbolic link to a folder elsewhere is not read."""
    root = make_release(tmp_path / "release", videos=3, frames=4, seed=7)
    elsewhere = tmp_path / "elsewhere"
    (root / "shards").rename(elsewhere)
    (root / "shards").symlink_to(elsewhere, target_is_directory=True)
    ds = acciturn_data.load(split=None, source=root)
    with pytest.raises(ReleaseError, match="symbolic link"):
        list(ds)
    with pytest.raises(UnsafePathError, match="symbolic link"):
        join_inside(root, SHARD, "test")
