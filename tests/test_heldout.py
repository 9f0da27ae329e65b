"""The synthetic-cars-heldout benchmark: written by builders.heldout from real renders, read and
scored by acciturn_data.eval (Python and CLI), checked for integrity and instance disjointness."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("pybullet")
pytest.importorskip("skimage")

from acciturn_data import so3  # noqa: E402
from acciturn_data.eval import evaluate, get_benchmark, write_rotations  # noqa: E402
from acciturn_data.outputs import OutputError  # noqa: E402
from builders import procedural  # noqa: E402
from builders.heldout import write_heldout  # noqa: E402
from builders.synthetic_cars import TRAIN_SEED_LIMIT, recipe, train_instance_seeds  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NAME = "synthetic-cars-heldout"


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    return write_heldout(tmp_path_factory.mktemp("ho") / "bench", n_test=10, n_calibration=6, image_size=96, seed=3)


def _rows(root, split):
    return [json.loads(line) for line in (root / f"{split}.jsonl").read_text().splitlines()]


def test_folder_rows_and_tight_crops(bench):
    test, cal = _rows(bench, "test"), _rows(bench, "calibration")
    meta = json.loads((bench / "benchmark.json").read_text())
    assert meta["benchmark"] == NAME and meta["counts"] == {"test": 10, "calibration": 6}
    assert len({r["image_id"] for r in test + cal}) == 16
    for r in test:
        R = np.asarray(r["R"])
        np.testing.assert_allclose(R, so3.euler_to_matrix(r["azimuth"], r["elevation"], r["inplane"], degrees=True), atol=1e-12)
        assert 0 <= r["elevation"] <= 35 and abs(r["inplane"]) <= 10
        mask = np.asarray(Image.open(bench / r["mask"])) > 127
        ys, xs = np.nonzero(mask)
        assert r["bbox_xyxy"] == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]  # tight box of the mask
        assert 0 < xs.min() and xs.max() < 95 and 0 < ys.min() and ys.max() < 95  # not cut by the border
        # the object's origin lies on the optical axis: it projects to the principal point
        K = np.asarray(r["K"])
        x = K @ (R @ np.zeros(3) + [0, 0, r["distance"]])
        np.testing.assert_allclose(x[:2] / x[2], [48, 48])
    items = {it.image_id: it for it in get_benchmark(NAME).items(str(bench))}
    crop = items[test[0]["image_id"]].load_crop()
    x0, y0, x1, y1 = test[0]["bbox_xyxy"]
    assert crop.size == (x1 - x0, y1 - y0)
    assert len({np.round(r["azimuth"]) for r in test}) == 10


def test_ground_truth_scores_perfectly_and_rotations_do_not(bench, tmp_path):
    b = get_benchmark(NAME)
    items = b.items(str(bench))
    cal = b.calibration_items(str(bench), 6, 0)
    ids = [it.image_id for it in items + cal]
    R = np.stack([it.R_gt for it in items + cal])
    write_rotations(tmp_path / "gt.jsonl", ids, R)
    m = evaluate(tmp_path / "gt.jsonl", benchmark=NAME, data=str(bench), bootstrap=20)["metrics"]
    assert m["acc_at_30"] == 1.0 and m["median_deg"] < 1e-6 and m["n"] == 10
    write_rotations(tmp_path / "r20.jsonl", ids, R @ so3.rot_z(np.radians(20.0)))
    m = evaluate(tmp_path / "r20.jsonl", benchmark=NAME, data=str(bench), bootstrap=20)["metrics"]
    assert m["acc_at_30"] == 1.0 and abs(m["median_deg"] - 20.0) < 1e-6
    write_rotations(tmp_path / "r40.jsonl", ids, R @ so3.rot_x(np.radians(40.0)))
    assert evaluate(tmp_path / "r40.jsonl", benchmark=NAME, data=str(bench), bootstrap=20)["metrics"]["acc_at_30"] == 0.0
    # a model in another global frame: wrong without calibration, exact with the calibration images
    D = so3.rot_x(1.1) @ so3.rot_z(-2.3)
    write_rotations(tmp_path / "frame.jsonl", ids, R @ D)
    m = evaluate(tmp_path / "frame.jsonl", benchmark=NAME, data=str(bench), bootstrap=20)["metrics"]
    assert m["acc_at_30"] == 0.0
    rep = evaluate(tmp_path / "frame.jsonl", benchmark=NAME, data=str(bench), calibrate_on="train:6", bootstrap=20)
    assert rep["metrics"]["acc_at_30"] == 1.0 and rep["metrics"]["median_deg"] < 1e-6
    np.testing.assert_allclose(np.asarray(rep["calibration"]["delta_R"]), D.T, atol=1e-9)
    with pytest.raises(ValueError, match="asked for 7 calibration items"):
        evaluate(tmp_path / "frame.jsonl", benchmark=NAME, data=str(bench), calibrate_on="train:7", bootstrap=20)


def test_instances_are_disjoint_from_training_and_from_each_other(bench):
    test = {r["instance"] for r in _rows(bench, "test")}
    cal = {r["instance"] for r in _rows(bench, "calibration")}
    assert len(test) == 10 and len(cal) == 6 and test.isdisjoint(cal)
    training = {c["mesh"] for c in recipe()["synthetic"]}
    assert test.isdisjoint(training) and cal.isdisjoint(training)
    for seed in range(5):
        drawn = train_instance_seeds(20000, seed)
        assert max(drawn) < TRAIN_SEED_LIMIT
        assert {f"car:{s}" for s in drawn}.isdisjoint(test | cal)
    assert min(procedural.parse(i)[1] for i in test | cal) >= TRAIN_SEED_LIMIT


def test_integrity_and_output_checks(bench, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(bench, copy)
    rows = _rows(copy, "test")
    rows[0]["R"] = np.eye(3).tolist()
    (copy / "test.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    with pytest.raises(ValueError, match="test.jsonl: its sha256 differs"):
        get_benchmark(NAME).items(str(copy))
    shutil.copy(bench / "test.jsonl", copy / "test.jsonl")
    img = copy / rows[1]["file"]
    img.write_bytes(img.read_bytes()[:-10] + b"0" * 10)
    items = {it.image_id: it for it in get_benchmark(NAME).items(str(copy))}
    with pytest.raises(ValueError, match="sha256 differs from the benchmark's record"):
        items[rows[1]["image_id"]].load_crop()
    with pytest.raises(ValueError, match="benchmark.json: not found"):
        get_benchmark(NAME).items(str(tmp_path))
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not a synthetic-cars-heldout folder"):
        write_heldout(foreign, 2, 2, image_size=64)
    assert (foreign / "notes.txt").read_text() == "mine"
    with pytest.raises(OutputError, match="pass --overwrite"):
        write_heldout(copy, 2, 2, image_size=64)


def test_same_arguments_same_files_and_overwrite(bench, tmp_path):
    again = write_heldout(tmp_path / "again", n_test=10, n_calibration=6, image_size=96, seed=3)
    assert (again / "benchmark.json").read_bytes() == (bench / "benchmark.json").read_bytes()
    for r in _rows(bench, "test"):
        assert (again / r["file"]).read_bytes() == (bench / r["file"]).read_bytes()
    write_heldout(again, n_test=2, n_calibration=1, image_size=64, overwrite=True)
    assert json.loads((again / "benchmark.json").read_text())["counts"] == {"test": 2, "calibration": 1}
    assert len(list((again / "images").glob("*.jpg"))) == 3


def test_cli_writes_lists_and_scores(tmp_path):
    out = tmp_path / "cli"
    res = subprocess.run([sys.executable, "-m", "builders.heldout", "--out", str(out), "--test", "3", "--calibration", "2",
                          "--size", "64"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert "3 test + 2 calibration images" in res.stdout
    cli = [sys.executable, "-m", "acciturn_data.cli", "eval", "--benchmark", NAME, "--data", str(out)]
    listed = subprocess.run(cli + ["--list-ids", "train:2"], capture_output=True, text=True, cwd=ROOT)
    assert listed.returncode == 0 and listed.stdout.split() == [r["image_id"] for r in _rows(out, "calibration")]
    rows = _rows(out, "test") + _rows(out, "calibration")
    write_rotations(tmp_path / "p.jsonl", [r["image_id"] for r in rows], np.asarray([r["R"] for r in rows]))
    res = subprocess.run(cli + ["--predictions", str(tmp_path / "p.jsonl"), "--out", str(tmp_path / "rep"),
                                "--calibrate-on", "train:2", "--bootstrap", "10"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert "Acc@30 100.0%" in res.stdout and "(n=3)" in res.stdout
    again = subprocess.run([sys.executable, "-m", "builders.heldout", "--out", str(out), "--test", "1"],
                           capture_output=True, text=True, cwd=ROOT)
    assert again.returncode == 2 and "pass --overwrite" in again.stderr and "Traceback" not in again.stderr
    (tmp_path / "empty").mkdir()
    bad = subprocess.run(cli[:-1] + [str(tmp_path / "empty"), "--predictions", str(tmp_path / "p.jsonl"), "--out", str(tmp_path / "r2")],
                         capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "benchmark.json: not found" in bad.stderr and "Traceback" not in bad.stderr
