"""Frame decoding keeps only the frames that stride / max_frames select."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

av = pytest.importorskip("av")

from builders.clips import Clip, iter_frames  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    """600 frames, 640x480, 30 fps; frame n shows a gradient shifted by 3n pixels."""
    path = tmp_path_factory.mktemp("video") / "turn.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=30)
        s.width, s.height, s.pix_fmt = 640, 480, "yuv420p"
        base = np.zeros((480, 640, 3), np.uint8)
        base[..., 0] = np.arange(640)[None, :] % 256
        base[..., 1] = np.arange(480)[:, None] % 256
        for n in range(600):
            for p in s.encode(av.VideoFrame.from_ndarray(np.roll(base, 3 * n, axis=1), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


# Peak RSS from VmHWM (this process's own memory map): ru_maxrss of an exec'd child keeps the
# high-water mark of the process it was forked from (a large pytest process).
_CHILD = """
import json, sys
from builders.clips import Clip, iter_frames
frames = [(n, im.size) for n, im, _ in iter_frames(Clip("v", sys.argv[1], max_frames=10))]
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print(json.dumps({"frames": frames, "peak_mb": hwm / 1024}))
"""


def test_600_frame_video_with_max_frames_10_stays_small(video):
    res = subprocess.run([sys.executable, "-c", _CHILD, str(video)], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    expected = np.unique(np.linspace(0, 599, 10).round().astype(int)).tolist()
    assert [n for n, _ in out["frames"]] == expected
    assert all(tuple(size) == (640, 480) for _, size in out["frames"])
    # all 600 decoded frames held as RGB images took ~816-868 MB; ten of them are ~9 MB
    assert out["peak_mb"] < 250, out["peak_mb"]


def test_window_stride_and_max_frames_select_the_same_frames_as_before(video):
    clip = Clip("v", str(video), start=1.0, end=10.0, stride=2, max_frames=5)
    got = list(iter_frames(clip))
    candidates = [n for n in range(600) if 1.0 <= n / 30 <= 10.0 and n % 2 == 0]
    expected = [candidates[k] for k in np.unique(np.linspace(0, len(candidates) - 1, 5).round().astype(int))]
    assert [n for n, _, _ in got] == expected and [name for _, _, name in got] == [f"frame{n:06d}" for n in expected]
    # the pixels are those of the selected frame, decoded independently here
    with av.open(str(video)) as c:
        ref = {n: np.asarray(f.to_image()) for n, f in enumerate(c.decode(video=0)) if n in expected}
    for n, im, _ in got:
        np.testing.assert_array_equal(np.asarray(im), ref[n])


def test_without_max_frames_every_strided_frame_is_yielded(video):
    got = [n for n, _, _ in iter_frames(Clip("v", str(video), stride=50))]
    assert got == list(range(0, 600, 50))
