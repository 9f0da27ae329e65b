"""The command line as a new user meets it: ACCITURN_SOURCE as the default SOURCE, download
counts, one-line argument errors, help for every option, one name per concept."""

import argparse

import pytest

import acciturn_data
from acciturn_data.cli import build_parser, main
from acciturn_data.testing import make_release
from http_server import FileServer

OURS = ("info", "verify", "eval", "download", "publish", "train", "calibrate", "predict")


def test_info_and_verify_read_ACCITURN_SOURCE(cli, release, monkeypatch):
    monkeypatch.delenv("ACCITURN_SOURCE", raising=False)
    rc, _, err = cli("info")
    assert rc == 2 and err.count("\n") == 0 and "no SOURCE given and ACCITURN_SOURCE is not set" in err
    monkeypatch.setenv("ACCITURN_SOURCE", str(release))
    rc, out, err = cli("info")
    assert rc == 0 and out.startswith("acciturn-fixture 0.0.1"), err
    rc, out, _ = cli("verify")
    assert rc == 0 and f"OK: {release}" in out


def test_download_says_how_many_samples_and_shards(cli, tmp_path, monkeypatch):
    monkeypatch.setenv("ACCITURN_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("ACCITURN_OFFLINE", raising=False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    rel = make_release(tmp_path / "release", videos=6, frames=5, seed=2, shard_target_bytes=1)
    want = acciturn_data.open_release(rel).select(split="train")
    shards = len(set(want["shard"].to_pylist()))
    with FileServer(rel) as srv:
        rc, out, err = cli("download", srv.url, "--split", "train", "--dest", tmp_path / "local")
    assert rc == 0, err
    assert f"{want.num_rows} samples in {shards} shard(s) (split train) ready in {tmp_path / 'local'}" in out


def test_argument_errors_are_one_line(cli, release):
    for args, want in ((["publish", release, "--repo", "not-a-repo"], "'not-a-repo' is not OWNER/NAME"),
                       (["publish", release, "--repo", "a/b/c"], "is not OWNER/NAME"),
                       (["train", "stage3"], "invalid choice: 'stage3'"),
                       (["nope"], "invalid choice: 'nope'"),
                       (["download", release, "--split", "training"], "invalid choice: 'training'")):
        rc, _, err = cli(*args)
        assert rc == 2 and err.count("\n") == 0 and want in err and "--help" in err, (args, err)


def _subparsers(parser):
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_every_option_has_help_and_one_name_per_concept():
    parser = build_parser()
    commands = _subparsers(parser)
    for name in OURS:
        for action in commands[name]._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"acciturn {name} {action.option_strings or action.dest}: no help text"
    # a release is SOURCE everywhere; a training config is NAME|FILE
    for name in ("train", "calibrate", "predict"):
        release = next(a for a in commands[name]._actions if "--release" in a.option_strings)
        assert release.metavar == "SOURCE", name
    for name in ("info", "verify", "download", "publish"):
        positional = next(a for a in commands[name]._actions if not a.option_strings and a.dest not in ("help",))
        assert positional.metavar == "SOURCE", name
    config = next(a for a in commands["train"]._actions if "--config" in a.option_strings)
    assert config.metavar == "NAME|FILE"


def test_debug_shows_the_traceback(release, tmp_path):
    from acciturn_data.errors import ReleaseError

    rc = main(["info", str(tmp_path / "missing")])
    assert rc == 2
    with pytest.raises(ReleaseError, match="no such release directory"):
        main(["info", str(tmp_path / "missing"), "--debug"])
