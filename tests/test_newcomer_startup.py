"""Start-up: ``acciturn --help`` imports no heavy module (torch, the builders' per-clip pipeline,
pycolmap, Ray, OpenCV, matplotlib), and a command line that names a command imports only that
command's registration (``acciturn info REL`` never imports the builders). Timings are in
``benchmarks/bench_cli_startup.py``; this checks what is imported."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "torchvision", "builders.pipeline", "builders.segment", "builders.qa", "builders.sfm", "pycolmap",
         "ray", "cv2", "matplotlib", "pybullet", "datasets", "acciturn_data.eval.formats")


def _imported(argv) -> set:
    """The modules of :data:`HEAVY` and ``builders*`` that ``acciturn ARGV`` imported."""
    code = ("import contextlib, io, sys\nfrom acciturn_data.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n    try:\n        main(%r)\n    except SystemExit:\n"
            "        pass\nprint(' '.join(sorted(m for m in sys.modules if m.startswith('builders') or m in %r)))"
            % (list(argv), HEAVY))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    return set(res.stdout.split())


@pytest.mark.parametrize("argv", [["--help"], ["build", "--help"], ["experiment", "--help"], ["nosuchcommand"]])
def test_help_imports_no_heavy_module(argv):
    loaded = _imported(argv)
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_a_named_command_loads_only_its_own_registration(release):
    assert not any(m.startswith("builders") for m in _imported(["info", str(release)]))
    assert not any(m.startswith("builders") for m in _imported(["verify", "--help"]))
    assert "builders.calibrate" in _imported(["calibrate", "--help"])  # the command's own module, and only it
    assert "builders.experiment" not in _imported(["calibrate", "--help"])
