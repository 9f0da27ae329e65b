"""Every subcommand registers the same way (a ``register(subparsers)`` of the library's own table
or of an ``acciturn.commands`` entry point) and shows in ``acciturn --help``; help never
imports torch."""

import subprocess
import sys
from pathlib import Path

from acciturn_data.cli import COMMANDS, build_parser, commands

ROOT = Path(__file__).resolve().parents[1]
EVERY = ["info", "verify", "eval", "download", "publish", "train", "predict", "build", "calibrate", "experiment", "clips"]


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)


def test_every_subcommand_is_registered_once_and_listed_in_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    registered = [ep.name for ep in commands()]
    assert sorted(registered) == sorted(EVERY), ("reinstall the package (pip install -e .) when an entry point is missing",
                                                 registered)
    assert list(sub.choices) == registered and len(set(registered)) == len(registered)
    assert set(COMMANDS) == {"info", "verify", "eval", "download", "publish", "train", "predict"}
    help_text = parser.format_help()
    for name in EVERY:
        assert any(line.split() and line.split()[0] == name for line in help_text.splitlines()), name
        assert sub.choices[name].get_default("func") is not None, name


def test_help_and_calibrate_help_import_no_torch():
    for argv in (["--help"], ["calibrate", "--help"], ["train", "--help"], ["predict", "--help"]):
        res = _run("import sys\nfrom acciturn_data.cli import main\ntry:\n    main(%r)\nexcept SystemExit as e:\n"
                   "    code = e.code\nprint('TORCH' if 'torch' in sys.modules else 'NO-TORCH')\nsys.exit(code)" % argv)
        assert res.returncode == 0, (argv, res.stderr)
        assert res.stdout.rstrip().endswith("NO-TORCH"), (argv, res.stdout[-300:])
    res = _run("from acciturn_data.cli import main; main(['calibrate', '--help'])")
    assert "--checkpoint FILE" in res.stdout and "--refine" in res.stdout and res.returncode == 0, res.stderr


def test_calibrate_mistakes_are_one_line(cli, release, tmp_path):
    rc, _, err = cli("calibrate", "--release", release, "--out", tmp_path / "cal")
    assert rc == 2 and err.startswith("acciturn calibrate: error: the following arguments are required: --checkpoint"), err
    rc, _, err = cli("calibrate", "--release", release, "--checkpoint", tmp_path / "none.pt", "--out", tmp_path / "cal")
    assert rc == 2 and len(err.splitlines()) == 1 and "none.pt" in err and "Traceback" not in err, err
