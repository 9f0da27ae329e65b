"""``python -m builders.demo --out DIR`` replaces only an earlier demo's output, never a foreign folder."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from acciturn_data.testing import make_release
from acciturn_data.outputs import OutputError
from builders.demo import prepare_output

ROOT = Path(__file__).resolve().parents[1]


def _demo(out: Path):
    res = subprocess.run([sys.executable, "-m", "builders.demo", "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    return res.returncode, res.stderr.strip()


@pytest.mark.parametrize("layout", ["user-file", "user-release-folder"])
def test_demo_never_replaces_a_foreign_folder(tmp_path, layout):
    out = tmp_path / "demo-out"
    target = out / "release" if layout == "user-release-folder" else out
    target.mkdir(parents=True)
    (target / "thesis.tex").write_text("years of work")
    rc, err = _demo(out)
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert str(out) in err and "not demo output" in err
    assert (target / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in out.rglob("*")) == sorted(["thesis.tex"] + (["release"] if target != out else []))


def _earlier_demo(out: Path) -> Path:
    make_release(out / "release", videos=2, frames=3)
    work = out / "work"
    (work / "clip_a" / "crops").mkdir(parents=True)
    (work / "clip_a" / "result.json").write_text("{}")
    (work / "sources" / "clip_a").mkdir(parents=True)
    (work / "state.json").write_text(json.dumps({"config_sha256": "x", "clip_ids": ["clip_a"], "clips": {}}))
    return work


def test_an_earlier_demo_output_is_recognised_and_its_work_cleared(tmp_path):
    out = tmp_path / "demo-out"
    work = _earlier_demo(out)
    prepare_output(out)
    assert sorted(p.name for p in work.iterdir()) == ["build.lock"]  # the lock file stays, unlocked
    assert (out / "release" / "manifest.json").exists()  # replaced atomically by the build itself


def test_a_user_file_in_an_earlier_demo_blocks_the_rerun(tmp_path):
    out = tmp_path / "demo-out"
    work = _earlier_demo(out)
    (work / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="holds notes.txt"):
        prepare_output(out)
    assert (work / "notes.txt").read_text() == "mine" and (work / "clip_a" / "result.json").exists()
    (work / "notes.txt").unlink()
    (out / "release" / "mine.txt").write_text("mine")
    with pytest.raises(OutputError, match="mine.txt"):
        prepare_output(out)
    assert (work / "clip_a" / "result.json").exists()
