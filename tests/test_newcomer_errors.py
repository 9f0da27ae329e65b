"""A newcomer's mistakes, each one line naming the problem (exit 2), never a traceback: the
demo's ``--out`` a file, an unknown build recipe, ``verify`` of a file, a checkpoint that is no
torch file, an empty download; library warnings print as ``acciturn CMD: warning: ...``."""

import subprocess
import sys
from pathlib import Path

from conftest import reseal

from acciturn_data.testing import make_release

ROOT = Path(__file__).resolve().parents[1]


def _one_error_line(err: str, prefix: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix) and "Traceback" not in err, err
    return lines[0]


def test_demo_out_that_is_a_file_is_one_line(tmp_path):
    afile = tmp_path / "afile.txt"
    afile.write_text("mine\n")
    res = subprocess.run([sys.executable, "-m", "builders.demo", "--out", str(afile)], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert res.returncode == 2, res.stderr
    line = _one_error_line(res.stderr, "demo: error: ")
    assert str(afile) in line and "is a file, not a folder" in line
    assert afile.read_text() == "mine\n" and sorted(p.name for p in tmp_path.iterdir()) == ["afile.txt"]


def test_build_of_an_unknown_recipe_lists_the_recipes(cli, tmp_path):
    rc, _, err = cli("build", "nosuchrecipe", "--out", tmp_path / "out")
    assert rc == 2, err
    line = _one_error_line(err, "acciturn build: error: nosuchrecipe: no such recipe or clip list")
    assert "synthetic-mini" in line and "acciturn-cars-v1" in line and "Errno" not in line
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.work").exists()


def test_verify_of_a_file_is_one_line_and_exit_2_like_info(cli, tmp_path):
    afile = tmp_path / "afile.txt"
    afile.write_text("x")
    rc_info, _, err_info = cli("info", afile)
    rc, out, err = cli("verify", afile)
    assert rc == rc_info == 2 and out == ""
    assert _one_error_line(err, "acciturn verify: error: ") == err_info.replace("acciturn info:", "acciturn verify:") \
        .replace("no such release directory", "is a file, not a release directory")
    rc, _, err = cli("verify", tmp_path / "missing")
    assert rc == 2 and _one_error_line(err, "acciturn verify: error: ").endswith("missing: no such release directory")


def test_calibrate_with_a_text_file_as_checkpoint_says_what_it_is(cli, release, tmp_path):
    ckpt = tmp_path / "afile.txt"
    ckpt.write_text("hello\n")
    rc, _, err = cli("calibrate", "--release", release, "--checkpoint", ckpt, "--out", tmp_path / "cal")
    assert rc == 2, err
    line = _one_error_line(err, "acciturn calibrate: error: ")
    assert str(ckpt) in line and "not a file written by torch.save" in line and "KeyError" not in line, line
    (tmp_path / "empty.pt").write_bytes(b"")
    rc, _, err = cli("calibrate", "--release", release, "--checkpoint", tmp_path / "empty.pt", "--out", tmp_path / "cal")
    assert rc == 2 and "the file is empty" in _one_error_line(err, "acciturn calibrate: error: ")
    assert not (tmp_path / "cal").exists()


def test_an_empty_download_is_an_error_and_writes_nothing(cli, release, env):
    dest = env / "dest"
    rc, out, err = cli("download", release, "--max-cali-err", "-3", "--dest", dest)
    assert rc == 2 and out == "", (rc, out, err)
    line = _one_error_line(err, "acciturn download: error: ")
    assert "max_cali_err=-3.0 selects none" in line and "nothing downloaded" in line
    assert not dest.exists() and not (env / "cache" / "releases").exists()


def test_library_warnings_print_as_one_line_of_the_command(tmp_path):
    rel = make_release(tmp_path / "release", videos=3, frames=4, seed=1)
    (rel / "README.md").write_text("# our own card\n")
    reseal(rel)  # the release lists its own README.md: publish stages it as it is, with a warning
    res = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "publish", str(rel), "--repo", "me/cars", "--dry-run",
                          "--out", str(tmp_path / "stage")], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    warning = [line for line in res.stderr.splitlines() if "warning" in line.lower()]
    assert warning == [f"acciturn publish: warning: {rel / 'README.md'}: the release lists its own README.md in "
                       "manifest.json; staged as it is, instead of the generated one"], res.stderr
    assert ".py:" not in res.stderr and "warnings.warn" not in res.stderr and "AcciturnWarning" not in res.stderr
