"""write_release never deletes what it did not write, and replaces a release atomically."""

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import acciturn_data
from acciturn_data.testing import make_release
from acciturn_data.verify import verify_release
from acciturn_data.outputs import PARTIAL_MARKER, OutputError, check_output, recover_release
from acciturn_data.writer import FrameSample, VideoEntry, write_release

ROOT = Path(__file__).resolve().parents[1]


def _one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text, text
    return text


def _user_folder(path: Path) -> Path:
    path.mkdir()
    (path / "thesis.tex").write_text("years of work")
    return path


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_users_folder_is_never_replaced(tmp_path, overwrite):
    out = _user_folder(tmp_path / "mydata")
    with pytest.raises(OutputError) as err:
        make_release_into(out, overwrite=overwrite)
    assert str(out) in _one_line(err.value) and "not an acciturn release" in str(err.value)
    assert (out / "thesis.tex").read_text() == "years of work"
    assert not (tmp_path / "mydata.partial").exists()


def make_release_into(out: Path, overwrite: bool, version: str = "0.0.2") -> Path:
    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (200, 10, 10)).save(buf, format="JPEG")
    return write_release(out, [VideoEntry("v", "train", "car", frames=[FrameSample(0, buf.getvalue(), np.eye(3))])],
                         name="x", version=version, build_config={}, overwrite=overwrite)


def test_our_release_is_replaced_only_when_asked(tmp_path):
    out = make_release(tmp_path / "r", videos=2, frames=3)
    with pytest.raises(OutputError) as err:
        make_release_into(out, overwrite=False)
    assert "--overwrite" in _one_line(err.value) and "overwrite=True" in str(err.value)
    assert acciturn_data.open_release(out).version == "0.0.1"
    make_release_into(out, overwrite=True)
    assert acciturn_data.open_release(out).version == "0.0.2"
    assert verify_release(out) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]  # no .partial, no .old, no marker left
    assert not (out / PARTIAL_MARKER).exists()


def test_a_user_file_inside_our_release_blocks_the_replacement(tmp_path):
    out = make_release(tmp_path / "r", videos=2, frames=3)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputError) as err:
        make_release_into(out, overwrite=True)
    assert "notes.txt" in _one_line(err.value)
    assert (out / "notes.txt").read_text() == "mine"
    assert acciturn_data.open_release(out).version == "0.0.1"


def test_a_foreign_partial_sibling_is_not_deleted(tmp_path):
    foreign = _user_folder(tmp_path / "r.partial")
    with pytest.raises(OutputError) as err:
        make_release_into(tmp_path / "r", overwrite=True)
    assert "r.partial" in _one_line(err.value)
    assert (foreign / "thesis.tex").exists()


def test_an_empty_folder_may_be_written(tmp_path):
    (tmp_path / "r").mkdir()
    make_release_into(tmp_path / "r", overwrite=False)
    assert acciturn_data.open_release(tmp_path / "r").version == "0.0.2"


def test_output_inside_or_above_an_input_is_refused(tmp_path):
    src = tmp_path / "clips" / "frames"
    src.mkdir(parents=True)
    for out, word in [(src, "is the input"), (src.parent, "contains the input"), (src / "rel", "is inside the input")]:
        with pytest.raises(OutputError, match=word) as err:
            check_output(out, "release", overwrite=True, inputs=[src])
        _one_line(err.value)


def test_failed_write_leaves_no_partial_and_keeps_the_old_release(tmp_path):
    out = make_release(tmp_path / "r", videos=2, frames=3)
    buf = io.BytesIO()
    Image.new("RGB", (8, 8)).save(buf, format="JPEG")
    bad = VideoEntry("v", "train", "car", frames=[FrameSample(0, buf.getvalue(), np.diag([1.0, 1.0, -1.0]))])
    with pytest.raises(ValueError, match=r"clip v frame 0: R_sfm is a reflection"):
        write_release(out, [bad], name="x", version="0.0.2", build_config={}, overwrite=True)
    assert acciturn_data.open_release(out).version == "0.0.1"
    assert not (tmp_path / "r.partial").exists()


@pytest.mark.parametrize("R,match", [(np.full((3, 3), np.nan), "R_sfm holds NaN"),
                                     (np.diag([-1.0, 1.0, 1.0]), "R_sfm is a reflection"),
                                     (2 * np.eye(3), "R_sfm is not a rotation")])
def test_writer_refuses_a_bad_R_sfm_naming_the_clip(tmp_path, R, match):
    buf = io.BytesIO()
    Image.new("RGB", (8, 8)).save(buf, format="JPEG")
    entry = VideoEntry("car_07", "train", "car", frames=[FrameSample(3, buf.getvalue(), R)])
    with pytest.raises(ValueError, match=f"clip car_07 frame 3: {match}"):
        write_release(tmp_path / "r", [entry], name="x", version="0.0.1", build_config={})


def test_writer_refuses_a_reflected_delta_R(tmp_path):
    buf = io.BytesIO()
    Image.new("RGB", (8, 8)).save(buf, format="JPEG")
    entry = VideoEntry("c1", "train", "car", frames=[FrameSample(0, buf.getvalue(), np.eye(3))],
                       delta_R=-np.eye(3), cali_err_deg=1.0)
    with pytest.raises(ValueError, match="clip c1: delta_R is a reflection"):
        write_release(tmp_path / "r", [entry], name="x", version="0.0.1", build_config={})


# Killing the writer: the child counts every filesystem step of the replacement (rename, swap,
# delete, create) and SIGKILLs itself just before step K. After each kill the release folder
# must hold a whole release, the old one or the new one.
_CHILD = r"""
import os, shutil, signal, sys
from pathlib import Path
import acciturn_data.outputs as w
from acciturn_data.testing import make_release

kill_at, out, no_exchange = int(sys.argv[1]), Path(sys.argv[2]), sys.argv[3] == "1"
count = [0]

def step(fn):
    def wrapped(*a, **k):
        count[0] += 1
        if count[0] == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        return fn(*a, **k)
    return wrapped

exchange = (lambda a, b: False) if no_exchange else w._exchange
w._exchange = step(exchange)
os.replace = step(os.replace)
shutil.rmtree = step(shutil.rmtree)
for name in ("unlink", "rmdir", "touch", "mkdir"):
    setattr(Path, name, step(getattr(Path, name)))
make_release(out, videos=2, frames=3, version="0.0.2")
print("steps", count[0])
"""


@pytest.mark.parametrize("no_exchange", [False, True], ids=["exchange", "two-renames"])
def test_killed_replacement_leaves_the_old_or_the_new_release(tmp_path, no_exchange):
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    out = tmp_path / "r"
    seen = set()
    for kill_at in range(1, 200):
        if not out.exists() and not (tmp_path / ".r.replaced-by-acciturn").exists():
            make_release(out, videos=2, frames=3, version="0.0.1")
        res = subprocess.run([sys.executable, str(script), str(kill_at), str(out), "1" if no_exchange else "0"],
                             capture_output=True, text=True, cwd=ROOT)
        recover_release(out)  # what the next write does first; a no-op after an exchange
        if no_exchange is False:
            assert out.is_dir()
        version = acciturn_data.open_release(out).version
        assert verify_release(out) == [], (kill_at, verify_release(out))
        seen.add(version)
        if res.returncode == 0:
            break
        assert res.returncode == -9, res.stderr
        # whatever was left behind is ours and does not block the next replacement
        make_release(out, videos=2, frames=3, version="0.0.1")
        assert acciturn_data.open_release(out).version == "0.0.1"
    else:
        pytest.fail("the writer never finished")
    assert seen == {"0.0.1", "0.0.2"} and kill_at > 10
    assert sorted(p.name for p in tmp_path.iterdir()) == ["child.py", "r"]
    assert json.loads((out / "manifest.json").read_text())["version"] == "0.0.2"


@pytest.mark.parametrize("no_exchange", [False, True], ids=["exchange", "two-renames"])
def test_a_users_own_old_backup_is_never_touched(tmp_path, monkeypatch, no_exchange):
    import acciturn_data.outputs as writer

    if no_exchange:
        monkeypatch.setattr(writer, "_exchange", lambda a, b: False)
    backup = make_release(tmp_path / "r.old", videos=2, frames=3)
    out = make_release(tmp_path / "r", videos=2, frames=3)
    make_release_into(out, overwrite=True)
    assert acciturn_data.open_release(backup).version == "0.0.1" and verify_release(backup) == []
