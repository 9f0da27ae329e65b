"""``make demo`` reads well: native log output goes to the demo's log, not the terminal; an earlier
demo's log is recognised, a foreign file of that name is not; (slow) the whole demo ends with a
calibrated release whose clean clips pass ``max_cali_err=7``."""

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from acciturn_data.outputs import OutputError
from builders.demo import prepare_output
from builders.terminal import LOG_HEADER as _LOG_HEADER
from builders.terminal import folder_size

ROOT = Path(__file__).resolve().parents[1]

SNIPPET = r"""
import os, subprocess, sys, warnings
from pathlib import Path
from builders.terminal import native_output_to
with native_output_to(Path(sys.argv[1])):
    print("visible line")
    os.write(1, b"native banner on fd 1\n")
    os.write(2, b"native error on fd 2\n")
    subprocess.run([sys.executable, "-c", "print('child process output')"])
    warnings.warn("a python warning")
print("after the context")
os.write(1, b"fd 1 restored\n")
"""


def test_native_output_goes_to_the_log_and_prints_to_the_terminal(tmp_path):
    log = tmp_path / "demo.log"
    r = subprocess.run([sys.executable, "-c", SNIPPET, str(log)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    terminal = r.stdout + r.stderr
    assert "visible line" in r.stdout and "after the context" in r.stdout and "fd 1 restored" in r.stdout
    for noise in ("native banner", "native error", "child process output", "a python warning"):
        assert noise not in terminal
        assert noise in log.read_text()
    assert log.read_bytes().startswith(_LOG_HEADER)


def test_an_earlier_demo_log_is_ours_a_foreign_one_is_not(tmp_path):
    out = tmp_path / "demo-out"
    out.mkdir()
    (out / "demo.log").write_bytes(_LOG_HEADER + b"pycolmap said things\n")
    prepare_output(out)  # an earlier demo's log: accepted
    (out / "demo.log").write_text("my own notes\n")
    with pytest.raises(OutputError, match="demo.log was not written by acciturn"):
        prepare_output(out)
    assert (out / "demo.log").read_text() == "my own notes\n"


def test_folder_size_counts_files(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x").write_bytes(b"1" * 1000)
    (tmp_path / "y").write_bytes(b"1" * 24)
    assert folder_size(tmp_path) == 1024


@pytest.mark.slow
def test_demo_end_to_end_reads_well(tmp_path):
    out = tmp_path / "demo-out"
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "builders.demo", "--out", str(out)], capture_output=True, text=True,
                       cwd=ROOT, timeout=1200)
    took = time.perf_counter() - t
    assert r.returncode == 0, r.stderr[-3000:]
    terminal = r.stdout + r.stderr
    assert not re.search(r"^[IWE]\d{8} ", terminal, re.M), "glog lines on the terminal"
    assert "pybullet build time" not in terminal
    assert "box_plain is meant to fail" in r.stdout and "(expected)" in r.stdout
    n = int(re.search(r"load\(split='train', max_cali_err=7\) → (\d+) samples", r.stdout).group(1))
    assert n > 0
    m = re.search(r"(\d+) of (\d+) posed clips have cali_err_deg ≤ 7", r.stdout)
    assert int(m.group(1)) * 2 > int(m.group(2)), r.stdout
    assert f"rm -rf {out / 'work'}" in r.stdout
    assert "pybullet build time" in (out / "demo.log").read_text()  # native output went to the log instead
    videos = json.loads((out / "release" / "manifest.json").read_text())
    assert videos["calibrated"] is True
    print(f"demo: {took:.0f} s")
