"""Two ``acciturn build`` processes on one work folder: the second is refused, naming the holder.

The first build is held inside its locked section deterministically: its first frame is a named
pipe, which Pillow blocks on until the test writes a PNG into it.
"""

import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import acciturn_data
from acciturn_data.verify import verify_release

pytestmark = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")


def _png() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.full((32, 32, 3), 90, np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _clips(tmp_path: Path) -> Path:
    frames = tmp_path / "frames"
    frames.mkdir()
    os.mkfifo(frames / "000.png")
    for k in (1, 2):
        (frames / f"{k:03d}.png").write_bytes(_png())
    (tmp_path / "clips.csv").write_text(f"clip_id,path,category\nc1,{frames},car\n")
    return tmp_path / "clips.csv"


def _build(clips: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "acciturn_data.cli", "build", str(clips), "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_holder(work: Path, proc: subprocess.Popen) -> dict:
    deadline = time.time() + 120
    while time.time() < deadline:
        if (work / "build.lock.json").exists():
            try:
                return json.loads((work / "build.lock.json").read_text())
            except ValueError:
                pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("the first build never took the lock")


def _release_pipe(fifo: Path) -> threading.Thread:
    def feed():
        with open(fifo, "wb") as f:  # blocks until the build opens the pipe for reading
            f.write(_png())

    t = threading.Thread(target=feed, daemon=True)
    t.start()
    return t


def test_a_second_build_on_the_same_work_folder_is_refused(tmp_path):
    clips = _clips(tmp_path)
    out, work = tmp_path / "out", tmp_path / "out.work"
    first = _build(clips, out)
    try:
        holder = _wait_for_holder(work, first)
        assert holder["pid"] == first.pid and holder["host"] == socket.gethostname()
        second = _build(clips, out)
        _, err = second.communicate(timeout=120)
        assert second.returncode == 2, err
        assert len(err.strip().splitlines()) == 1, err
        assert f"another build is running in this work folder (pid {first.pid} on {socket.gethostname()}" in err
        assert str(work) in err
        assert first.poll() is None  # the holder was not disturbed
        _release_pipe(work.parent / "frames" / "000.png")
        _, err = first.communicate(timeout=120)
        assert first.returncode == 0, err
    finally:
        if first.poll() is None:
            first.kill()
    assert verify_release(out) == []
    videos = acciturn_data.open_release(out).videos.to_pylist()
    assert [(v["video_id"], v["status"]) for v in videos] == [("c1", "failed")]  # 3 frames: too few
    assert not (work / "build.lock.json").exists()


def test_a_killed_build_does_not_keep_the_lock(tmp_path):
    clips = _clips(tmp_path)
    out, work = tmp_path / "out", tmp_path / "out.work"
    first = _build(clips, out)
    try:
        _wait_for_holder(work, first)
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    fifo = tmp_path / "frames" / "000.png"
    fifo.unlink()
    fifo.write_bytes(_png())
    second = _build(clips, out)
    _, err = second.communicate(timeout=120)
    assert second.returncode == 0, err
    assert verify_release(out) == []
