"""The network settings as one TransferConfig: built once from arguments and the environment,
an explicit argument winning, a bad variable one clear error; the sources that carry it. Against
a real HTTP server on 127.0.0.1 (tests/http_server.py)."""

import re
from pathlib import Path

import pytest

import acciturn_data
from acciturn_data.downloads import download
from acciturn_data.errors import ConfigError
from acciturn_data.remote import DownloadError, HubFiles, MirrorFiles, remote_files
from acciturn_data.sources import ReleaseFiles, resolve_files
from acciturn_data.transfer import SETTINGS, TransferConfig
from http_server import FileServer

ROOT = Path(__file__).resolve().parents[1]


def test_the_environment_is_read_when_the_config_is_built_and_never_after(env, monkeypatch):
    monkeypatch.setenv("ACCITURN_RETRIES", "7")
    monkeypatch.setenv("ACCITURN_DEADLINE", "12.5")
    monkeypatch.setenv("ACCITURN_RANGE_GAP", "1e3")
    cfg = TransferConfig()
    assert (cfg.retries, cfg.deadline_s, cfg.range_gap, cfg.cache_dir) == (7, 12.5, 1000, str(env / "cache"))
    monkeypatch.setenv("ACCITURN_RETRIES", "1")
    monkeypatch.setenv("ACCITURN_DEADLINE", "abc")  # not even a bad value is seen any more
    monkeypatch.setenv("ACCITURN_CACHE", str(env / "elsewhere"))
    monkeypatch.setenv("ACCITURN_OFFLINE", "1")
    assert (cfg.retries, cfg.deadline_s, cfg.cache_dir, cfg.offline) == (7, 12.5, str(env / "cache"), False)
    with pytest.raises(Exception):
        cfg.retries = 0  # frozen


def test_a_download_keeps_the_settings_it_started_with(env, rel, monkeypatch):
    cfg = TransferConfig()
    monkeypatch.setenv("ACCITURN_CACHE", str(env / "later"))  # changed after the config was built
    with FileServer(rel) as srv:
        out = download(srv.url, split="train", dest=env / "D", transfer=cfg)
    assert list((env / "cache" / "blobs").rglob("*")) and not (env / "later").exists()
    assert (out / "index.parquet").resolve().is_relative_to(env / "cache")


def test_an_explicit_argument_wins_over_the_environment(env, rel, monkeypatch):
    monkeypatch.setenv("ACCITURN_RETRIES", "3")
    monkeypatch.setenv("ACCITURN_OFFLINE", "1")
    cfg = TransferConfig(retries=0, offline=False, cache_dir=str(env / "mine"))
    assert (cfg.retries, cfg.offline, cfg.cache_dir) == (0, False, str(env / "mine"))
    assert TransferConfig().retries == 3 and TransferConfig().offline is True
    with FileServer(rel) as srv:
        srv.status["manifest.json"] = 503
        with pytest.raises(DownloadError, match="503"):
            download(srv.url, dest=env / "D", transfer=cfg)
        assert srv.requests["manifest.json"] == 1  # retries=0 given, not the environment's 3
        del srv.status["manifest.json"]
        out = download(srv.url, split="train", dest=env / "D", transfer=cfg)  # online, despite ACCITURN_OFFLINE
    assert (out / "index.parquet").resolve().is_relative_to(env / "mine")


def test_a_limit_given_to_a_source_object_is_applied_by_open_release(env, rel):
    with FileServer(rel) as srv:
        files = remote_files(srv.url, transfer=TransferConfig(max_manifest_bytes=100))
        assert resolve_files(files) is files  # a source object is used as it is
        with pytest.raises(DownloadError, match="manifest.json.*announces [0-9]+ bytes, more than the 100 allowed"):
            acciturn_data.open_release(files)
        ds = acciturn_data.load(split=None, source=remote_files(srv.url, transfer=TransferConfig(range_gap=0)))
        assert ds.release.files.transfer.range_gap == 0 and len(list(ds)) == len(ds)


@pytest.mark.parametrize("var, value", [("ACCITURN_DEADLINE", "abc"), ("ACCITURN_RETRIES", "2.5"),
                                        ("ACCITURN_OFFLINE", "maybe"), ("ACCITURN_RANGE_CONNECTIONS", "0"),
                                        ("ACCITURN_MIN_RATE", "-1")])
def test_a_bad_variable_is_one_error_naming_it(env, monkeypatch, cli, var, value):
    monkeypatch.setenv(var, value)
    with pytest.raises(ConfigError, match=rf"^{var}='{re.escape(value)}'"):
        TransferConfig()
    with pytest.raises(ConfigError, match=var):
        acciturn_data.load(source="http://127.0.0.1:9/nothing")  # before any connection is tried
    rc, out, err = cli("download", "http://127.0.0.1:9/nothing", "--dest", env / "D")
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("acciturn download: error: ") and var in err, err
    assert not (env / "D").exists()


def test_explicit_values_are_checked_too():
    with pytest.raises(ConfigError, match=r"TransferConfig\(deadline_s=\.\.\.\): deadline_s must be above 0"):
        TransferConfig(deadline_s=0)
    with pytest.raises(ConfigError, match=r"transfer\.retries: expected an integer or null, got 'x'"):
        TransferConfig.from_dict({"retries": "x"})
    with pytest.raises(ConfigError, match=r"transfer\.retrys: unknown key; did you mean 'retries'\?"):
        TransferConfig.from_dict({"retrys": 1})
    assert TransferConfig.from_dict({"retries": 2, "range_whole": 1}).retries == 2


def test_the_cli_offline_flag_fetches_nothing(env, rel, cli):
    with FileServer(rel) as srv:
        rc, _, err = cli("download", srv.url, "--offline", "--dest", env / "D")
        assert sum(srv.requests.values()) == 0
    assert rc == 2 and "offline: no cached manifest.json" in err and len(err.splitlines()) == 1, err


def test_mirrors_and_the_hub_are_two_source_classes():
    mirror = remote_files("http://a.example/rel  http://b.example/rel", version="1.0.0")
    hub = remote_files("hf://datasets/owner/name", version="1.0.0")
    assert isinstance(mirror, MirrorFiles) and isinstance(hub, HubFiles)
    assert isinstance(mirror, ReleaseFiles) and isinstance(hub, ReleaseFiles)
    assert mirror.bases == ["http://a.example/rel/1.0.0", "http://b.example/rel/1.0.0"]
    assert hub.describe() == "hf://datasets/owner/name@v1.0.0"
    with pytest.raises(ValueError, match="hf://datasets/OWNER/NAME"):
        remote_files("hf://models/x/y")


def test_every_setting_is_in_the_documented_table():
    doc = (ROOT / "docs" / "remote.md").read_text()
    table = doc[doc.index("| setting |"):]
    for name, (variables, _, _) in SETTINGS.items():
        row = next((line for line in table.splitlines() if line.startswith(f"| `{name}` |")), None)
        assert row is not None, name
        assert all(f"`{var}`" in row for var in variables), (name, row)
