"""``acciturn build``: --out and --work never replace what the project did not write.

The clips here fail fast (fewer frames than ``min_frames``), so no SfM runs: a build still writes
a release recording the failed clip, which is all these tests need.
"""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import acciturn_data
from acciturn_data.outputs import OutputError
from builders.build import build
from helpers import run_cli


def _clips(tmp_path: Path, clip_id: str = "c1") -> Path:
    frames = tmp_path / "videos" / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    for k in range(3):
        Image.fromarray(np.full((32, 32, 3), 40 * k, np.uint8)).save(frames / f"{k:03d}.png")
    path = tmp_path / f"{clip_id}.csv"
    path.write_text(f"clip_id,path,category\n{clip_id},{frames},car\n")
    return path


def _cli(*args):
    res = run_cli("build", *args)
    return res.returncode, res.stderr.strip()


def _frames(tmp_path: Path):
    return sorted(p.name for p in (tmp_path / "videos" / "frames").iterdir())


def test_build_never_replaces_a_users_folder(tmp_path):
    clips = _clips(tmp_path)
    out = tmp_path / "mydata"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    for extra in ([], ["--overwrite"]):
        rc, err = _cli(clips, "--out", out, *extra)
        assert rc == 2 and len(err.splitlines()) == 1, err
        assert str(out) in err and "not an acciturn release" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] and (out / "notes.txt").read_text() == "mine"
    assert not (tmp_path / "mydata.work").exists()  # refused before any work


@pytest.mark.parametrize("where", ["frames", "videos", "tmp"])
def test_build_out_equal_to_or_above_the_clips_is_refused(tmp_path, where):
    clips = _clips(tmp_path)
    out = {"frames": tmp_path / "videos" / "frames", "videos": tmp_path / "videos", "tmp": tmp_path}[where]
    rc, err = _cli(clips, "--out", out, "--overwrite", "--work", tmp_path.parent / f"{tmp_path.name}-work")
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert str(out) in err
    assert _frames(tmp_path) == ["000.png", "001.png", "002.png"] and clips.exists()


def test_build_out_inside_the_clips_is_refused(tmp_path):
    clips = _clips(tmp_path)
    out = tmp_path / "videos" / "frames" / "release"
    rc, err = _cli(clips, "--out", out, "--work", tmp_path / "w")
    assert rc == 2 and "is inside the input" in err and len(err.splitlines()) == 1, err
    assert not out.exists() and _frames(tmp_path) == ["000.png", "001.png", "002.png"]


def test_build_work_folder_must_be_ours(tmp_path):
    clips = _clips(tmp_path)
    work = tmp_path / "scratch"
    work.mkdir()
    (work / "c1").mkdir()
    (work / "c1" / "keep.txt").write_text("mine")  # a folder named like the clip: a build would start it over
    rc, err = _cli(clips, "--out", tmp_path / "out", "--work", work)
    assert rc == 2 and "not an acciturn build work folder" in err and len(err.splitlines()) == 1, err
    assert (work / "c1" / "keep.txt").read_text() == "mine"
    rc, err = _cli(clips, "--out", tmp_path / "out", "--work", tmp_path / "out" / "w")
    assert rc == 2 and "overlap" in err and len(err.splitlines()) == 1, err


def test_build_replaces_its_own_release_only_with_overwrite(tmp_path):
    clips = _clips(tmp_path)
    out = tmp_path / "out"
    assert _cli(clips, "--out", out)[0] == 0
    manifest = (out / "manifest.json").read_bytes()
    rc, err = _cli(clips, "--out", out)
    assert rc == 2 and "--overwrite" in err and len(err.splitlines()) == 1, err
    assert (out / "manifest.json").read_bytes() == manifest
    assert _cli(clips, "--out", out, "--overwrite")[0] == 0
    assert acciturn_data.open_release(out).videos.to_pylist()[0]["status"] == "failed"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c1.csv", "out", "out.work", "videos"]


def test_work_of_another_configuration_starts_over_only_when_asked(tmp_path):
    clips = _clips(tmp_path)
    out, work = tmp_path / "out", tmp_path / "out.work"
    build(str(clips), out)
    other = _clips(tmp_path, "c2")
    out2 = tmp_path / "out2"
    with pytest.raises(OutputError, match="another configuration; pass --overwrite"):
        build(str(other), out2, work=work)
    (work / "mine.txt").write_text("mine")
    with pytest.raises(OutputError, match="holds mine.txt"):
        build(str(other), out2, work=work, overwrite=True)
    assert (work / "c1" / "result.json").exists() and (work / "mine.txt").exists()
    (work / "mine.txt").unlink()
    build(str(other), out2, work=work, overwrite=True)
    assert not (work / "c1").exists() and (work / "c2" / "result.json").exists()
    assert json.loads((work / "state.json").read_text())["clip_ids"] == ["c2"]
    assert [v["video_id"] for v in acciturn_data.open_release(out2).videos.to_pylist()] == ["c2"]
