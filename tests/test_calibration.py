"""Per-clip calibration (numpy only): recovery of ΔR, error tracking noise, flipped clips."""

import json

import numpy as np
import pytest

import acciturn_data
from acciturn_data import so3
from acciturn_data.testing import make_release, noise_rotations
from builders.calibrate import calibrate_release


def _clip(rng, n=60, step=6.0):
    az = np.arange(n) * step
    R_true = so3.euler_to_matrix(az, np.full(n, 15.0), np.zeros(n), degrees=True)
    S = so3.random_rotations(1, rng)[0]
    return R_true, R_true @ S, S


def test_noise_free_recovers_delta_within_1_degree():
    rng = np.random.default_rng(0)
    for _ in range(10):
        R_true, R_sfm, S = _clip(rng)
        delta, err = so3.calibrate(R_sfm, R_true)
        assert so3.geodesic_deg(delta, S.T) < 1.0 and err < 1e-6


@pytest.mark.parametrize("noise_deg", [2.0, 5.0, 10.0, 20.0])
def test_calibration_error_tracks_injected_noise(noise_deg):
    rng = np.random.default_rng(1)
    R_true, R_sfm, S = _clip(rng, n=120)
    R_pred = R_true @ noise_rotations(120, np.full(120, noise_deg), rng)
    delta, err = so3.calibrate(R_sfm, R_pred, refine=True)
    assert 0.6 * noise_deg < err < 1.4 * noise_deg
    assert so3.geodesic_deg(delta, S.T) < max(1.0, 0.5 * noise_deg)


def test_front_back_flips_exceed_25_degrees():
    rng = np.random.default_rng(2)
    R_true, R_sfm, _ = _clip(rng, n=80)
    R_pred = R_true.copy()
    flip = so3.rot_z(np.pi)  # object turned by 180° about its up axis: front and rear swapped
    R_pred[::3] = R_true[::3] @ flip
    _, err = so3.calibrate(R_sfm, R_pred)
    assert err > 25


def test_calibrated_release_excludes_flipped_clips(tmp_path):
    src = make_release(tmp_path / "src", videos=6, frames=20, seed=4, calibrated=False)
    ds = acciturn_data.load(split=None, source=src)
    rng = np.random.default_rng(5)
    flipped = {"clip0001", "clip0004"}
    R_canon = so3.random_rotations(1, rng)[0]  # the network's emergent frame vs the mesh frame
    preds = {}
    for k, s in zip(ds.keys, ds):
        R = s["R_gt"] @ R_canon @ noise_rotations(1, [2.0], rng)[0]
        if s["video_id"] in flipped and s["frame_index"] % 4 == 0:
            R = s["R_gt"] @ so3.rot_z(np.pi) @ R_canon
        preds[k] = R
    out = calibrate_release(src, tmp_path / "cal", preds, checkpoint_sha256="ab" * 32)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["calibrated"] and manifest["version"] == "0.1.0" and manifest["parent"]["version"] == "0.0.1"
    assert manifest["stage1_checkpoint_sha256"] == "ab" * 32
    assert not json.loads((src / "manifest.json").read_text())["calibrated"]  # input untouched
    videos = {v["video_id"]: v for v in acciturn_data.open_release(out).videos.to_pylist()}
    for vid, v in videos.items():
        assert (v["cali_err_deg"] > 25) == (vid in flipped), (vid, v["cali_err_deg"])
    kept = acciturn_data.load(split=None, max_cali_err=7, source=out)
    assert set(kept.video_ids) == set(videos) - flipped
    for s in kept:  # R_cali = R_sfm @ delta lands in the network's frame: R_gt @ R_canon
        assert so3.geodesic_deg(s["R_cali"], s["R_gt"] @ R_canon) < 5


def _identity_predictions(src):
    ds = acciturn_data.load(split=None, source=src)
    return {k: np.eye(3) for k in ds.keys}


def test_calibrate_release_never_replaces_a_users_folder(tmp_path):
    src = make_release(tmp_path / "src", videos=2, frames=4, seed=1, calibrated=False)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "data.csv").write_text("mine")
    preds = _identity_predictions(src)
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="not an acciturn release") as err:
            calibrate_release(src, out, preds, overwrite=overwrite)
        assert "\n" not in str(err.value) and str(out) in str(err.value)
    assert (out / "data.csv").read_text() == "mine" and len(list(out.iterdir())) == 1
    with pytest.raises(FileExistsError, match="is the input"):
        calibrate_release(src, src, preds, overwrite=True)
    assert not json.loads((src / "manifest.json").read_text())["calibrated"]


def test_calibrate_release_replaces_its_own_output_only_when_asked(tmp_path):
    src = make_release(tmp_path / "src", videos=2, frames=4, seed=1, calibrated=False)
    preds = _identity_predictions(src)
    out = calibrate_release(src, tmp_path / "cal", preds, version="0.1.0")
    with pytest.raises(FileExistsError, match="--overwrite"):
        calibrate_release(src, out, preds, version="0.2.0")
    assert acciturn_data.open_release(out).version == "0.1.0"
    calibrate_release(src, out, preds, version="0.2.0", overwrite=True)
    assert acciturn_data.open_release(out).version == "0.2.0"


def test_a_calibrated_release_never_reuses_its_parents_version(tmp_path):
    from builders.calibrate import calibrated_version
    from acciturn_data.errors import ConfigError

    src = make_release(tmp_path / "src", videos=2, frames=4, seed=1, calibrated=False, version="0.1.0")
    preds = _identity_predictions(src)
    with pytest.raises(ConfigError, match=r"version 0\.1\.0 is the uncalibrated parent's version.*default 0\.2\.0"):
        calibrate_release(src, tmp_path / "same", preds, version="0.1.0")
    assert not (tmp_path / "same").exists()
    out = calibrate_release(src, tmp_path / "cal", preds)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["version"] == calibrated_version("0.1.0") == "0.2.0"
    parent_sha = __import__("hashlib").sha256((src / "manifest.json").read_bytes()).hexdigest()
    assert manifest["parent"] == {"name": "acciturn-fixture", "version": "0.1.0", "manifest_sha256": parent_sha}
    with pytest.raises(ValueError, match=r"predictions for .*: 8 problem\(s\)"):
        calibrate_release(src, tmp_path / "none", {}, version="0.3.0")
