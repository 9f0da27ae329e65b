"""Every long step shows a progress bar with a count and an ETA on stderr, also when stderr is
not a terminal (here: a pipe), and stdout keeps only the results; ``ACCITURN_PROGRESS=0``
switches the bars off."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from acciturn_data.testing import make_release
from helpers import tiny_train

ROOT = Path(__file__).resolve().parents[1]
TINY = tiny_train()


def _run(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True, cwd=ROOT, timeout=timeout,
                          env=dict(os.environ, **(env or {})))


def _bar(stderr: str, desc: str, done: int, total: int) -> str:
    """The last state of the bar ``desc`` in ``stderr``, asserted complete (``done/total``, with
    tqdm's ``[elapsed<remaining, rate]``)."""
    states = [s for s in re.split(r"[\r\n]", stderr) if s.startswith(f"{desc}:")]
    assert states, (desc, stderr[-2000:])
    last = states[-1]
    assert f"| {done}/{total} [" in last and re.search(r"\[\d\d:\d\d<\d\d:\d\d", last), last
    return last


def test_build_shows_a_bar_of_its_clips(tmp_path):
    lines = ["clip_id,path,category"]
    for clip in ("c1", "c2"):  # too few frames: each clip fails fast, without SfM
        frames = tmp_path / clip
        frames.mkdir()
        for k in range(3):
            Image.fromarray(np.full((32, 32, 3), 40 * k, np.uint8)).save(frames / f"{k:03d}.png")
        lines.append(f"{clip},{frames},car")
    (tmp_path / "clips.csv").write_text("\n".join(lines) + "\n")
    res = _run("-m", "acciturn_data.cli", "build", tmp_path / "clips.csv", "--out", tmp_path / "rel")
    assert res.returncode == 0, res.stderr
    _bar(res.stderr, "clips", 2, 2)
    assert "clips:" not in res.stdout and "release:" in res.stdout
    log = tmp_path / "rel.work" / "build.log"  # native output goes there, not to the terminal
    assert log.is_file() and f"native log (pycolmap, child processes): {log}" in res.stdout


def test_heldout_rendering_shows_bars_and_ACCITURN_PROGRESS_0_hides_them(tmp_path):
    res = _run("-m", "builders.heldout", "--out", tmp_path / "h", "--test", 2, "--calibration", 1, "--size", 48)
    assert res.returncode == 0, res.stderr
    _bar(res.stderr, "rendering test", 2, 2)
    _bar(res.stderr, "rendering calibration", 1, 1)
    res = _run("-m", "builders.heldout", "--out", tmp_path / "h2", "--test", 2, "--calibration", 1, "--size", 48,
               env={"ACCITURN_PROGRESS": "0"})
    assert res.returncode == 0 and "rendering" not in res.stderr, res.stderr


def test_train_shows_steps_and_loss_and_calibrate_its_predictions(cli, tmp_path):
    rel = make_release(tmp_path / "release", videos=4, frames=6, seed=2, calibrated=False)
    (tmp_path / "tiny.json").write_text(json.dumps(TINY))
    rc, out, err = cli("train", "stage1", "--release", rel, "--out", tmp_path / "run", "--config", tmp_path / "tiny.json")
    assert rc == 0, err
    last = _bar(err, "stage1 epoch 1/1", 3, 3)
    assert re.search(r"loss=\d+\.\d{4}", last), last
    assert "epoch" not in out
    rc, out, err = cli("calibrate", "--release", rel, "--checkpoint", tmp_path / "run" / "model.pt", "--out", tmp_path / "cal")
    assert rc == 0, err
    _bar(err, "predicting", 1, 1)  # 24 samples: one batch of 64
    assert "predicting" not in out and "calibrated release written to" in out
