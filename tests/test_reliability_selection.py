"""What a selection means: a NaN calibration error is "not calibrated" for the filter, the loader
and verify alike; a partial download refuses at `load` a selection it does not hold."""

import io
import math

import numpy as np
import pytest

import acciturn_data
from acciturn_data import ReleaseError, so3
from acciturn_data.errors import SelectionError
from acciturn_data.release import Selection
from acciturn_data.testing import render_axes
from acciturn_data.verify import verify_release
from acciturn_data.writer import FrameSample, VideoEntry, write_release

from http_server import FileServer


def _jpeg(image):
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=90)
    return out.getvalue()


def _nan_release(path):
    """Three calibrated train clips written by the writer; clip0001's calibration error is NaN."""
    rng = np.random.default_rng(0)
    entries = []
    for v, err in enumerate([2.0, float("nan"), 9.0]):
        R = so3.random_rotations(3, rng)
        frames = [FrameSample(frame_index=i, jpeg=_jpeg(render_axes(R[i], 32)), R_sfm=R[i]) for i in range(3)]
        entries.append(VideoEntry(video_id=f"clip{v:04d}", split="train", category="car", frames=frames,
                                  delta_R=np.eye(3), cali_err_deg=err))
    return write_release(path, entries, name="nan-fixture", version="0.0.1", build_config={"test": "nan"})


def test_a_nan_calibration_error_means_not_calibrated_everywhere(tmp_path):
    root = _nan_release(tmp_path / "rel")
    assert verify_release(root) == []  # record and index both hold NaN: they agree
    everything = acciturn_data.load(root, split=None)
    assert len(everything) == 9
    samples = [everything[i] for i in range(len(everything))]  # served, the NaN as NaN
    errs = {s["video_id"]: s["cali_err_deg"] for s in samples}
    assert errs["clip0000"] == 2.0 and errs["clip0002"] == 9.0 and math.isnan(errs["clip0001"])
    assert len(list(everything)) == 9
    for bound, clips in ((float("inf"), {"clip0000", "clip0002"}), (1e9, {"clip0000", "clip0002"}),
                         (5, {"clip0000"})):
        assert set(acciturn_data.load(root, split=None, max_cali_err=bound).video_ids) == clips
    for nan in (float("nan"), np.float64("nan")):
        with pytest.raises(SelectionError, match="not NaN"):
            acciturn_data.load(root, split=None, max_cali_err=nan)
        with pytest.raises(SelectionError, match="not NaN"):
            Selection(None, nan)


# -- 15: a partial download refuses what it does not hold ----------------------------------------

def test_a_partial_download_refuses_a_selection_it_does_not_hold(env, rel):
    from acciturn_data.downloads import download

    dest = env / "train-only"
    with FileServer(rel) as srv:
        download(srv.url, split="train", dest=dest)
    assert len(acciturn_data.load(dest, split="train")) > 0
    assert verify_release(dest) == []  # what it holds is intact (its record is borne out)
    n_test = len(acciturn_data.load(rel, split="test"))
    for split in ("test", None, ["train", "val"]):
        with pytest.raises(ReleaseError, match=rf"{dest}: a partial download does not hold \d+ of the \d+ sample"):
            acciturn_data.load(dest, split=split)
    with pytest.raises(ReleaseError, match=f"does not hold {n_test} of the {n_test} sample"):
        acciturn_data.load(dest, split="test")
    clip = acciturn_data.load(dest, split="train").video_ids[0]
    assert len(acciturn_data.load(dest, split=None, video_ids=[clip])) > 0  # what it holds, by any filter
