"""Clip-list and mask errors name the file (and line); the CLI prints them as one line."""

import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from builders.clips import read_clip_list
from builders.segment import given_masks


@pytest.mark.parametrize("suffix,body,message", [
    (".csv", "clip_id,path,category\na,x,car\nb,y,car,extra\n", ":3: 1 more cell(s) than the header has columns"),
    (".csv", "clip_id,path,category,fx\na,x,car,1.5\n\nb,y,car,wide\n", ":4: fx must be a number, not 'wide'"),
    (".csv", "clip_id,path,category\na.b,x,car\n", ":2: invalid video id 'a.b'"),
    (".csv", "clip_id,path,category\na,x,car\na,y,car\n", ":3: duplicate clip_id a (first at "),
    (".csv", "clip_id,path,path\na,x,y\n", ":1: header repeats column(s) ['path']"),
    (".csv", "clip_id,path,stride\na,x,0\n", ":2: stride and max_frames must be at least 1"),
    (".jsonl", '{"clip_id": "a", "path": "x"}\n{"clip_id": "b", "path": \n', ":2: not valid JSON"),
    (".jsonl", '{"clip_id": "a", "path": "x"}\n\n["b", "y"]\n', ":3: expected an object"),
    (".jsonl", '{"clip_id": "a", "path": "x", "max_frames": "ten"}\n', ":1: max_frames must be an integer, not 'ten'"),
])
def test_clip_list_errors_name_file_and_line(tmp_path, suffix, body, message):
    path = tmp_path / f"clips{suffix}"
    path.write_text(body)
    with pytest.raises(ValueError) as err:
        read_clip_list(path)
    assert str(err.value).startswith(str(path)) and message in str(err.value), str(err.value)


def test_build_cli_prints_a_clip_list_error_as_one_line(tmp_path):
    path = tmp_path / "clips.csv"
    path.write_text("clip_id,path,category,fx\na,x,car,wide\n")
    res = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "build", str(path), "--out", str(tmp_path / "out")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and res.stderr.strip() == f"acciturn build: error: {path}:2: fx must be a number, not 'wide'"


def test_mask_errors_name_the_file(tmp_path):
    good = tmp_path / "0.png"
    Image.fromarray(np.full((20, 30), 255, np.uint8)).save(good)
    bad = tmp_path / "1.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ValueError, match=f"{bad}: not a readable mask image"):
        given_masks([good, bad])
    with pytest.raises(ValueError, match=f"{good}: mask is 30x20 px, its frame is 32x20 px"):
        given_masks([good], sizes=[(32, 20)])
    masks = given_masks([good, tmp_path / "missing.png"], sizes=[(30, 20), (30, 20)])
    assert masks[0].all() and masks[1] is None


def test_a_bad_clip_list_leaves_no_work_folder(tmp_path):
    path = tmp_path / "clips.csv"
    path.write_text("clip_id,path\na.b,x\n")
    res = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "build", str(path), "--out", str(tmp_path / "out")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and f"{path}:2: invalid video id" in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clips.csv"]
