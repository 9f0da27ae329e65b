"""The light library imports without torch; the evaluator never imports the baseline; nothing in
acciturn_data imports builders."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_light_modules_import_without_torch():
    code = ("import sys; import acciturn_data, acciturn_data.so3, acciturn_data.loader, acciturn_data.pairs, "
            "acciturn_data.eval, acciturn_data.remote, acciturn_data.publish, acciturn_data.verify, acciturn_data.testing, "
            "acciturn_data.baseline.calibrate, acciturn_data.cli; "
            "bad = [m for m in ('torch', 'torchvision', 'acciturn_data.baseline.train', 'builders', 'pycolmap') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr


def test_evaluator_does_not_import_the_baseline():
    for path in (ROOT / "acciturn_data" / "eval").glob("*.py"):
        imports = re.findall(r"^\s*(?:from|import)\s+(\S+)", path.read_text(), re.M)
        assert not any("baseline" in i for i in imports), path


def test_acciturn_data_never_imports_builders():
    for path in (ROOT / "acciturn_data").rglob("*.py"):
        imports = re.findall(r"^\s*(?:from|import)\s+(\S+)", path.read_text(), re.M)
        assert not any(i.startswith("builders") for i in imports), path
