"""builders.records rebuilds the writer's records from a release: written again, they give the
same samples and clips; the build's global step (stage 1, then calibration) runs on them."""

import json

import numpy as np
import pytest

import acciturn_data
from acciturn_data.partition import group_positions
from acciturn_data.testing import make_release
from acciturn_data.writer import VideoEntry, write_release
from builders.records import CLIP_FIELDS, clip_fields, frame_sample, release_frames


def _entries(root):
    release = acciturn_data.open_release(str(root))
    ds = acciturn_data.load(split=None, source=str(root))
    by_video = group_positions(ds.video_ids)
    entries = [VideoEntry(**clip_fields(v), frames=release_frames(ds, by_video.get(v["video_id"], [])))
               for v in release.videos.to_pylist()]
    return release, entries


def test_records_of_a_release_write_the_same_release(tmp_path):
    raw = make_release(tmp_path / "raw", videos=5, frames=6, seed=2, calibrated=False, failed_videos=1)
    release, entries = _entries(raw)
    assert {e.status for e in entries} == {"ok", "failed"} and all(e.frames for e in entries if e.status == "ok")
    again = write_release(tmp_path / "again", entries, name=release.name, version=release.version,
                          build_config=release.manifest["build"]["config"], license=release.manifest.get("license"))
    a, b = (acciturn_data.load(split=None, source=str(r)) for r in (raw, again))
    assert a.keys == b.keys and len(a) == sum(len(e.frames) for e in entries)
    np.testing.assert_allclose(a.R_sfm(), b.R_sfm(), atol=1e-12)  # the writer re-projects rotations: last bits only
    same = ("frame_index", "K", "bbox_xyxy", "R_gt")
    for i in range(len(a)):
        ra, rb = a.raw(i), b.raw(i)
        assert ra["jpg"] == rb["jpg"] and ra.get("mask.png") == rb.get("mask.png")
        ja, jb = json.loads(ra["json"]), json.loads(rb["json"])
        assert {k: ja[k] for k in same} == {k: jb[k] for k in same}
    assert acciturn_data.open_release(str(again)).videos.to_pylist() == release.videos.to_pylist()


def test_frame_sample_takes_a_frame_record():
    rec = {"frame_index": 7, "R_sfm": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "R_gt": None, "K": [[50, 0, 16], [0, 50, 16], [0, 0, 1]],
           "bbox_xyxy": [1.0, 2.0, 3.0, 4.0]}
    f = frame_sample(rec, b"jpeg", None)
    assert f.frame_index == 7 and f.R_gt is None and f.K.shape == (3, 3) and f.R_sfm.shape == (3, 3) and f.mask_png is None
    assert "frames" not in CLIP_FIELDS and "cali_err_deg" not in CLIP_FIELDS and "qa_fov_deg" in CLIP_FIELDS


def test_build_global_step_trains_stage1_and_calibrates(tmp_path):
    pytest.importorskip("torch")
    from builders.build import _calibrated

    raw = make_release(tmp_path / "raw", videos=4, frames=6, seed=4, calibrated=False)
    release, entries = _entries(raw)
    stage1 = {"backbone": "resnet18", "init": "random", "image_size": 32, "batch_size": 4, "num_workers": 0, "epochs": 1,
              "steps_per_epoch": 1, "checkpoint_every": 0, "pairs": {"pairs_per_video": 2}}
    out = _calibrated(entries, tmp_path / "work", tmp_path / "out", release.name, "0.3.0", {"recipe": "t"}, stage1, None)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["calibrated"] and manifest["version"] == "0.4.0" and manifest["parent"]["version"] == "0.3.0"
    assert (tmp_path / "work" / "stage1" / "model.pt").is_file()
    assert manifest["stage1_checkpoint_sha256"] == __import__("hashlib").sha256(
        (tmp_path / "work" / "stage1" / "model.pt").read_bytes()).hexdigest()
