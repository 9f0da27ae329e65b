"""The calibration filter on the fixture's axis drawings (``acciturn experiment method --size
axes``): a corrupted copy of a release changes only the chosen training clips' SfM rotations;
through the real writer, reader and calibration, a stage-1 model that is right up to its own
frame (``R_pred = R_gt @ G``) calibrates clean clips to 0° and ranks every corrupted clip above
them; and (smoke) the whole experiment runs on the axes domain."""

import json

import numpy as np
import pytest

import acciturn_data
from acciturn_data import so3
from acciturn_data.testing import make_release
from builders.calibrate import calibrate_release
from builders.corrupt import corrupt_release
from builders.experiment_report import auroc


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    splits = ["train", "train", "train", "train", "val"] * 3
    return make_release(tmp_path_factory.mktemp("axes") / "clean", videos=15, frames=10, seed=4, image_size=32,
                        calibrated=False, splits=splits)


@pytest.fixture(scope="module")
def corrupted(clean, tmp_path_factory):
    return corrupt_release(str(clean), tmp_path_factory.mktemp("axes") / "corrupt", {"share": 0.5, "seed": 2})


def test_the_copy_changes_only_the_chosen_train_clips_sfm(clean, corrupted):
    path, record = corrupted
    assert len(record["clips"]) == round(0.5 * 12) and record["eligible"] == sorted(record["eligible"])
    a, b = acciturn_data.load(split=None, source=str(clean)), acciturn_data.load(split=None, source=str(path))
    assert a.keys == b.keys
    manifest = acciturn_data.open_release(str(path)).manifest
    assert manifest["build"]["config"]["corruption"]["clips"] == record["clips"]
    Ra, Rb = a.R_sfm(), b.R_sfm()
    for i in range(len(a)):
        vid = a.video_ids[i]
        assert np.array_equal(a[i]["R_gt"], b[i]["R_gt"]) and a.raw(i)["jpg"] == b.raw(i)["jpg"]
        if vid not in record["clips"]:
            np.testing.assert_allclose(Ra[i], Rb[i], atol=1e-6)
    changed = {a.video_ids[i] for i in range(len(a)) if so3.geodesic_deg(Ra[i], Rb[i]) > 1.0}
    assert changed == set(record["clips"])  # every chosen clip is changed (a flip leaves part of its frames)
    splits = dict(zip(*(acciturn_data.open_release(str(path)).videos.column(c).to_pylist() for c in ("video_id", "split"))))
    assert {splits[v] for v in record["clips"]} == {"train"}


def test_a_model_right_up_to_its_own_frame_separates_corrupt_from_clean(corrupted, tmp_path):
    """R_cali = R_sfm @ delta with R_pred ≈ R_sfm @ delta: the clips' SfM frames S (R_sfm = R_gt @ S)
    and the network's frame G (R_pred = R_gt @ G) are both on the right, so clean clips calibrate
    to 0° and their R_cali is R_gt @ G."""
    path, record = corrupted
    ds = acciturn_data.load(split=None, source=str(path))
    G = so3.random_rotations(1, np.random.default_rng(9))[0]
    preds = {k: ds[i]["R_gt"] @ G for i, k in enumerate(ds.keys)}
    cal = calibrate_release(str(path), tmp_path / "cal", preds)
    videos = [v for v in acciturn_data.open_release(str(cal)).videos.to_pylist() if v["split"] == "train"]
    errs = {v["video_id"]: v["cali_err_deg"] for v in videos}
    bad = [vid in record["clips"] for vid in errs]
    assert auroc(list(errs.values()), bad) == 1.0
    assert max(e for vid, e in errs.items() if vid not in record["clips"]) < 1e-4
    assert min(e for vid, e in errs.items() if vid in record["clips"]) > 7.0
    cds = acciturn_data.load(split="train", source=str(cal))
    clean_rows = [i for i, vid in enumerate(cds.video_ids) if vid not in record["clips"]]
    for i in clean_rows[:20]:
        assert so3.geodesic_deg(cds[i]["R_cali"], cds[i]["R_gt"] @ G) < 1e-3


def test_axes_experiment_smoke(tmp_path):
    """Every step of the experiment on the axes domain, in seconds: the corrupted share of the
    training clips, a held-out release of new clips, every model scored, the report written."""
    from builders.experiment import STEPS, run_experiment, settings_for, stale_steps

    out = tmp_path / "exp"
    report = run_experiment("axes-tiny", out, overrides={"recipe": {"frames": 6}, "heldout": {"frames": 6}})
    assert report["settings"]["domain"] == "axes"
    assert set(json.loads((out / "experiment.json").read_text())["done"]) == set(STEPS)
    assert report["clips"]["train_ok"] == 8 and report["clips"]["train_corrupt"] == round(0.4 * 8)
    assert report["measured"]["cali_err_auroc_injected"] is not None
    models = {m["model"]: m for m in report["models"]}
    assert models["stage1"]["heldout_n"] == 2 * 6 and models["stage2-none"]["val_acc_at_30"] is not None
    assert acciturn_data.open_release(str(out / "heldout")).videos.column("split").to_pylist() == ["test"] * 4
    assert "Method experiment (axes-tiny)" in (out / "report.md").read_text()
    base = settings_for("axes-tiny")
    assert stale_steps(base, settings_for("axes-tiny", {"corrupt": {"share": 0.5}}))[:2] == ["build", "stage1"]
    assert stale_steps(base, dict(base, domain="cars"))[:2] == ["build", "heldout"]
