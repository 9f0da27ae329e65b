"""Evaluator: metric, PASCAL3D+ reader, formats, calibration, reports, CLI."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from acciturn_data import so3
from acciturn_data.eval import PredictionFormatError, evaluate, evaluate_model, get_benchmark, write_rotations
from acciturn_data.eval.formats import read_rotations
from acciturn_data.eval.pascal3d import select_objects
from acciturn_data.hashing import sha256_file
from pascal3d_tree import make_tree


def lookat_rotation(a_deg, e_deg, t_deg):
    """Camera-from-object from the camera's position on the viewing sphere (PASCAL3D+
    toolkit geometry: C = (cos e sin a, -cos e cos a, sin e), looking at the origin with the
    object's z up), then the in-plane rotation about the optical axis. Independent of so3."""
    a, e, t = np.radians([a_deg, e_deg, t_deg])
    C = np.array([np.cos(e) * np.sin(a), -np.cos(e) * np.cos(a), np.sin(e)])
    f = -C / np.linalg.norm(C)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    c, s = np.cos(-t), np.sin(-t)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R


def acos_error_deg(R1, R2):
    return np.degrees(np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1)))


def test_metric_matches_independent_formula_on_random_triples():
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(2000):
        p = (rng.uniform(-180, 180), rng.uniform(-89, 89), rng.uniform(-180, 180))
        g = (rng.uniform(-180, 180), rng.uniform(-89, 89), rng.uniform(-180, 180))
        ours = float(so3.geodesic_deg(so3.euler_to_matrix(*p, degrees=True), so3.euler_to_matrix(*g, degrees=True)))
        ref = acos_error_deg(lookat_rotation(*p), lookat_rotation(*g))
        if ref > 0.1:  # arccos loses precision near 0
            worst = max(worst, abs(ours - ref))
    assert worst < 1e-6
    np.testing.assert_allclose(lookat_rotation(30, 10, 5), so3.euler_to_matrix(30, 10, 5, degrees=True), atol=1e-12)
    ref = acos_error_deg(lookat_rotation(45, -10, 15), lookat_rotation(50, 5, -10))
    assert abs(ref - 29.3247) < 5e-5


def test_acc_uses_less_or_equal_30():
    from acciturn_data.eval.metrics import accuracy, summarize

    assert accuracy(np.array([30.0, 30.0000001, 10.0])) == pytest.approx(2 / 3)
    s = summarize(np.array([1.0, 2.0, 40.0, 50.0, 3.0]), bootstrap=200)
    assert s["acc_at_30"] == 0.6 and s["median_deg"] == 3.0
    assert s["ci95"]["acc_at_30"][0] <= 0.6 <= s["ci95"]["acc_at_30"][1]


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return make_tree(tmp_path_factory.mktemp("p3d") / "PASCAL3D+_release1.1")


def test_annotation_reader_filters(tree):
    val = {o.image_id: o for o in select_objects(tree, "pascal", "val")}
    f = {k: v for k, v in val.items() if k.startswith("2011_filters")}
    assert set(f) == {"2011_filters_5", "2011_filters_6", "2011_filters_7"}
    assert (f["2011_filters_5"].azimuth, f["2011_filters_5"].elevation) == (55, 15)  # distance 0: coarse
    assert (f["2011_filters_6"].azimuth, f["2011_filters_6"].elevation) == (65, 25)  # no fine fields: coarse
    assert f["2011_filters_7"].theta == 3
    train = {o.image_id for o in select_objects(tree, "pascal", "train")}
    assert "2012_trainfilters_2" in train and "2012_trainfilters_0" not in train and "2012_trainfilters_1" not in train
    assert not any(k.startswith("2009_000000") for k in train)  # a val id listed in train is excluded
    assert len(val) == 30 + 3
    imnet = select_objects(tree, "imagenet", "val")
    assert [o.image_id for o in imnet] == ["n02814533_0_0", "n02814533_1_0", "n02814533_2_0"]


def _write_preds(path, ids, R, **extra):
    with open(path, "w") as f:
        for k, M in zip(ids, R):
            f.write(json.dumps(dict({"image_id": k, "R": np.asarray(M).tolist()}, **extra)) + "\n")
    return path


def test_calibration_recovers_fixed_rotation(tree, tmp_path):
    bench = get_benchmark("pascal3d-car-voc")
    items = bench.items(str(tree)) + bench.calibration_items(str(tree), 20, seed=0)
    Q = so3.random_rotations(1, np.random.default_rng(4))[0]
    # R_gt = R_pred @ Q  <=>  R_pred = R_gt @ Qᵀ
    path = _write_preds(tmp_path / "p.jsonl", [i.image_id for i in items], [i.R_gt @ Q.T for i in items])
    raw = evaluate(path, benchmark="pascal3d-car-voc", data=str(tree), bootstrap=0)
    assert raw["metrics"]["acc_at_30"] < 1.0 or raw["metrics"]["median_deg"] > 1
    rep = evaluate(path, benchmark="pascal3d-car-voc", data=str(tree), calibrate_on="train:20", out=tmp_path / "r")
    assert rep["metrics"]["acc_at_30"] == 1.0 and rep["metrics"]["median_deg"] < 1e-6
    assert so3.geodesic_deg(np.array(rep["calibration"]["delta_R"]), Q) < 1e-6
    files = {p.name for p in (tmp_path / "r").iterdir()}
    assert {"report.json", "report.md", "per_image.csv", "error_cdf.png", "error_vs_azimuth.png"} <= files
    saved = json.loads((tmp_path / "r" / "report.json").read_text())
    assert saved["benchmark"]["name"] == "pascal3d-car-voc" and len(saved["benchmark"]["ids_sha256"]) == 64
    assert saved["predictions"]["sha256"] == sha256_file(path)
    assert saved["library_version"]


def test_calibration_predictions_must_be_present(tree, tmp_path):
    bench = get_benchmark("pascal3d-car-voc")
    items = bench.items(str(tree))
    path = _write_preds(tmp_path / "p.jsonl", [i.image_id for i in items], [i.R_gt for i in items])
    with pytest.raises(PredictionFormatError, match="missing predictions for 5"):
        evaluate(path, benchmark="pascal3d-car-voc", data=str(tree), calibrate_on="train:5")


def test_representations_and_conventions_agree(tree, tmp_path):
    bench = get_benchmark("pascal3d-car-voc")
    items = bench.items(str(tree))
    rng = np.random.default_rng(1)
    noisy = [i.R_gt @ so3.matrix_from_axis_angle(rng.normal(scale=0.3, size=3)) for i in items]
    ids = [i.image_id for i in items]
    base = evaluate(_write_preds(tmp_path / "a.jsonl", ids, noisy), benchmark="pascal3d-car-voc", data=str(tree), bootstrap=0)
    flip = np.diag([1.0, -1.0, -1.0])
    pas = evaluate(_write_preds(tmp_path / "b.jsonl", ids, [flip @ R for R in noisy], convention="pascal3d"),
                   benchmark="pascal3d-car-voc", data=str(tree), bootstrap=0)
    from scipy.spatial.transform import Rotation

    with open(tmp_path / "c.csv", "w") as f:
        f.write("image_id,qw,qx,qy,qz\n")
        for k, R in zip(ids, noisy):
            x, y, z, w = Rotation.from_matrix(R).as_quat()
            f.write(f"{k},{float(w)!r},{float(x)!r},{float(y)!r},{float(z)!r}\n")
    quat = evaluate(tmp_path / "c.csv", benchmark="pascal3d-car-voc", data=str(tree), bootstrap=0)
    with open(tmp_path / "d.jsonl", "w") as f:
        for k, R in zip(ids, noisy):
            a, e, t = so3.matrix_to_euler(R)
            f.write(json.dumps({"image_id": k, "azimuth": a, "elevation": e, "inplane": t, "unit": "rad"}) + "\n")
    eul = evaluate(tmp_path / "d.jsonl", benchmark="pascal3d-car-voc", data=str(tree), bootstrap=0)
    for other in (pas, quat, eul):
        assert other["metrics"]["median_deg"] == pytest.approx(base["metrics"]["median_deg"], abs=1e-6)
        assert other["metrics"]["acc_at_30"] == base["metrics"]["acc_at_30"]


def test_every_malformed_case_is_listed(tree, tmp_path):
    items = get_benchmark("pascal3d-car-voc").items(str(tree))
    ids = [i.image_id for i in items]
    good = np.eye(3).tolist()
    lines = [
        {"image_id": ids[0], "R": good},
        {"image_id": ids[0], "R": good},                                        # duplicate (line 2)
        {"image_id": "nope_0", "R": good},                                      # unknown (line 3)
        {"image_id": ids[1], "R": [[1, 0, 0], [0, 1, 0], [0, 0, float("nan")]]},  # NaN (line 4)
        {"image_id": ids[2], "R": [[1, 0.2, 0], [0, 1, 0], [0, 0, 1]]},        # not orthonormal (line 5)
        {"image_id": ids[3], "azimuth": 120, "elevation": 10, "inplane": 0, "unit": "rad"},  # degrees as rad (6)
        {"image_id": ids[4], "R": good, "quat": [1, 0, 0, 0]},                  # two representations (7)
        {"image_id": ids[5], "azimuth": 1.0, "elevation": 0.1},                 # incomplete Euler (8)
        {"image_id": ids[6], "quat": [1, 0, 0, float("inf")]},                  # inf (9)
        {"image_id": ids[7], "R": [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]},          # reflection (10)
    ]
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\n{not json\n")
    with pytest.raises(PredictionFormatError) as exc:
        evaluate(path, benchmark="pascal3d-car-voc", data=str(tree))
    text = "\n".join(exc.value.problems)
    for needle in ["line 2 (image_id %s): duplicate" % ids[0], "line 3 (image_id nope_0): unknown",
                   "line 4 (image_id %s): NaN" % ids[1], "line 5 (image_id %s): R is not a rotation" % ids[2],
                   "line 6 (image_id %s): azimuth 120, elevation 10 out of range for unit rad (degrees given with unit rad?)" % ids[3],
                   "line 7 (image_id %s): give exactly one" % ids[4], "line 8 (image_id %s)" % ids[5],
                   "line 9 (image_id %s): NaN, inf" % ids[6], "line 10 (image_id %s): R is not a rotation" % ids[7],
                   "line 11: not valid JSON", "missing predictions for"]:
        assert needle in text, needle
    assert str(path) in str(exc.value)


def test_radians_given_as_degrees_are_flagged(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "p.jsonl"
    path.write_text("".join(json.dumps({"image_id": f"i{k}", "azimuth": float(rng.uniform(-3, 3)),
                                        "elevation": float(rng.uniform(-1, 1)), "inplane": 0.0}) + "\n" for k in range(30)))
    with pytest.raises(PredictionFormatError, match="radians given with unit deg"):
        read_rotations(path)


def test_turntable_heldout_scores_relative_rotations(release, tmp_path):
    import acciturn_data

    ds = acciturn_data.load("test", source=release)
    rng = np.random.default_rng(2)
    frames = {v: so3.random_rotations(1, rng)[0] for v in set(ds.video_ids)}
    R_gt = [s["R_gt"] for s in ds]
    exact = [R @ frames[v] for R, v in zip(R_gt, ds.video_ids)]  # any per-clip frame: relative rotations exact
    rep = evaluate(write_rotations(tmp_path / "a.jsonl", ds.keys, exact), benchmark="turntable-heldout",
                   data=str(release), out=tmp_path / "r")
    assert rep["scored_on"] == "relative_pairs" and rep["metrics"]["median_deg"] < 1e-6
    n_pairs = sum(k * (k - 1) // 2 for k in [ds.video_ids.count(v) for v in set(ds.video_ids)])
    assert rep["metrics"]["n"] == n_pairs
    noisy = [R @ so3.matrix_from_axis_angle(rng.normal(scale=0.5, size=3)) for R in exact]
    rep2 = evaluate(write_rotations(tmp_path / "b.jsonl", ds.keys, noisy), benchmark="turntable-heldout", data=str(release))
    assert rep2["metrics"]["median_deg"] > 10


def test_evaluate_model_runs_a_callable(tree, tmp_path):
    seen = []

    def model(crops):
        seen.extend(c.size for c in crops)
        return np.stack([so3.euler_to_matrix(0, 20, 0, degrees=True)] * len(crops))

    rep = evaluate_model(model, "pascal3d-car-voc", str(tree), batch_size=8, calibrate_on="train:10", out=tmp_path / "m")
    items = get_benchmark("pascal3d-car-voc").items(str(tree))
    assert len(seen) == len(items) + 10 and seen[0] == (60, 52)  # ground-truth box crops
    assert (tmp_path / "m" / "predictions.jsonl").exists() and rep["metrics"]["n"] == len(items)


def test_cli_custom_ground_truth(tmp_path):
    rng = np.random.default_rng(3)
    R = so3.random_rotations(50, rng)
    ids = [f"img{k}" for k in range(50)]
    gt = write_rotations(tmp_path / "gt.jsonl", ids, R)
    noise = so3.matrix_from_axis_angle(rng.normal(scale=0.2, size=(50, 3)))
    pred = write_rotations(tmp_path / "pred.jsonl", ids, R @ noise)
    out = tmp_path / "report"
    res = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "eval", "--ground-truth", str(gt),
                          "--predictions", str(pred), "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    report = json.loads((out / "report.json").read_text())
    errs = so3.geodesic_deg(R @ noise, R)
    assert report["metrics"]["acc_at_30"] == pytest.approx(np.mean(errs <= 30))
    assert report["metrics"]["median_deg"] == pytest.approx(np.median(errs))
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"image_id": "img0", "R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}) + "\n")
    res = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "eval", "--ground-truth", str(gt),
                          "--predictions", str(bad), "--out", str(tmp_path / "report2")], capture_output=True, text=True)
    assert res.returncode == 2 and "R is not a rotation" in res.stderr and "missing predictions for 49" in res.stderr


@pytest.mark.parametrize("rows", [1, 3, 19])
def test_radians_given_as_degrees_are_flagged_whatever_the_count(tmp_path, rows):
    path = tmp_path / "p.jsonl"
    path.write_text("".join(json.dumps({"image_id": f"i{k}", "azimuth": 0.5 + 0.1 * k, "elevation": 0.2, "inplane": 0.0}) + "\n"
                            for k in range(rows)))
    with pytest.raises(PredictionFormatError, match=rf"all {rows} Euler row\(s\) in degrees lie within"):
        read_rotations(path)
    text = path.read_text()
    path.write_text(text.replace('"inplane": 0.0', '"inplane": 0.0, "unit": "rad"'))
    assert len(read_rotations(path).ids) == rows  # the same numbers, declared radians, are fine
    path.write_text(text.replace('"inplane": 0.0', '"inplane": 0.0, "unit": "deg"'))
    assert len(read_rotations(path).ids) == rows  # or declared degrees row by row: taken at their word


def test_degree_rows_beyond_pi_are_accepted(tmp_path):
    path = tmp_path / "p.jsonl"
    path.write_text(json.dumps({"image_id": "a", "azimuth": 45.0, "elevation": 2.0, "inplane": 0.0}) + "\n")
    assert read_rotations(path).ids == ["a"]


def _csv_header():
    return "image_id," + ",".join(f"r{i}{j}" for i in range(3) for j in range(3))


def test_csv_row_with_extra_or_missing_cells_is_refused(tmp_path):
    eye = "1,0,0,0,1,0,0,0,1"
    path = tmp_path / "p.csv"
    path.write_text(f"{_csv_header()}\na,{eye}\nb,{eye},0.5\nc,1,0,0\n")
    with pytest.raises(PredictionFormatError) as exc:
        read_rotations(path)
    assert "line 3: 11 cells, the header has 10" in exc.value.problems
    assert "line 4: 4 cells, the header has 10" in exc.value.problems
    assert str(path) in str(exc.value)


def test_csv_duplicate_header_is_refused(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text(f"{_csv_header()},r00\na,1,0,0,0,1,0,0,0,1,-1\n")
    with pytest.raises(PredictionFormatError, match=r"line 1: header .* repeats column\(s\) \['r00'\]"):
        read_rotations(path)


def test_jsonl_duplicate_keys_are_refused(tmp_path):
    path = tmp_path / "p.jsonl"
    eye = json.dumps(np.eye(3).tolist())
    path.write_text('{"image_id": "a", "R": %s}\n{"image_id": "b", "R": %s, "R": %s}\n' % (eye, eye, json.dumps((-np.eye(3)).tolist())))
    with pytest.raises(PredictionFormatError) as exc:
        read_rotations(path)
    assert exc.value.problems == ["line 2: key 'R' appears twice (which one is meant is ambiguous)"]


def _gt_and_pred(tmp_path):
    R = so3.random_rotations(5, np.random.default_rng(0))
    ids = [f"img{k}" for k in range(5)]
    return write_rotations(tmp_path / "gt.jsonl", ids, R), write_rotations(tmp_path / "pred.jsonl", ids, R)


def _eval_cli(gt, pred, out, *extra):
    return subprocess.run([sys.executable, "-m", "acciturn_data.cli", "eval", "--ground-truth", str(gt),
                           "--predictions", str(pred), "--out", str(out), "--bootstrap", "10", *extra],
                          capture_output=True, text=True)


def test_eval_never_writes_into_a_users_folder(tmp_path):
    gt, pred = _gt_and_pred(tmp_path)
    out = tmp_path / "results"
    out.mkdir()
    (out / "report.json").write_text("my own notes")
    for extra in ([], ["--overwrite"]):
        res = _eval_cli(gt, pred, out, *extra)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert str(out) in res.stderr and "not an acciturn report folder" in res.stderr
    assert (out / "report.json").read_text() == "my own notes" and len(list(out.iterdir())) == 1


def test_eval_replaces_its_own_report_only_when_asked(tmp_path):
    gt, pred = _gt_and_pred(tmp_path)
    out = tmp_path / "rep"
    assert _eval_cli(gt, pred, out).returncode == 0
    res = _eval_cli(gt, pred, out)
    assert res.returncode == 2 and "--overwrite" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert _eval_cli(gt, pred, out, "--overwrite").returncode == 0


def test_eval_report_inside_the_input_is_refused(tmp_path):
    gt, pred = _gt_and_pred(tmp_path)
    data = tmp_path / "data"
    data.mkdir()
    gt2 = data / "gt.jsonl"
    gt2.write_bytes(gt.read_bytes())
    res = _eval_cli(gt2, pred, data)
    assert res.returncode == 2 and "contains the input" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in data.iterdir()) == ["gt.jsonl"]


# -- hostile prediction files: each a one-line error naming the file and the line -----------------

_EYE = np.eye(3).tolist()


def _refused_in_one_line(path, line, **kw):
    """The one-line message of ``read_rotations(path)``'s refusal; it names the file and ``line``."""
    with pytest.raises(PredictionFormatError) as exc:
        read_rotations(path, **kw)
    msg = exc.value.cli_message
    assert "\n" not in msg and str(path) in msg and len(msg) < 2000, msg[:3000]
    if line is not None:
        assert f"line {line}:" in msg or f"line {line} (image_id" in msg, msg
    return msg


def test_csv_cell_over_the_csv_field_limit_is_a_problem_of_its_line(tmp_path):
    path = tmp_path / "p.csv"
    cells = ",".join(str(v) for v in np.eye(3).ravel())
    header = "image_id," + ",".join(f"r{i}{j}" for i in range(3) for j in range(3))
    path.write_text(f"{header}\na,{cells}\n{'x' * (200 << 10)},{cells}\nb,{cells}\n")
    msg = _refused_in_one_line(path, 3)
    assert "field limit" in msg


def test_jsonl_with_a_unicode_line_separator_inside_a_string_is_read(tmp_path):
    path = tmp_path / "p.jsonl"
    ids = ["a\u2028b", "c\u2029d\x85e"]
    path.write_text("".join(json.dumps({"image_id": k, "R": _EYE}, ensure_ascii=False) + "\n" for k in ids),
                    encoding="utf-8")
    assert read_rotations(path).ids == ids


def test_a_huge_image_id_is_cut_in_the_message(tmp_path):
    path = tmp_path / "p.jsonl"
    huge = "x" * (8 << 20)
    path.write_text(json.dumps({"image_id": huge, "R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}) + "\n"
                    + json.dumps({"image_id": huge + "\n", "R": _EYE}) + "\n")
    msg = _refused_in_one_line(path, 1, expected_ids={"a"})
    assert "(8388608 characters)" in msg


def test_a_fifo_as_the_predictions_file_is_refused_at_once(tmp_path):
    import threading

    path = tmp_path / "p.jsonl"
    os.mkfifo(path)
    result = {}

    def read():
        try:
            read_rotations(path)
        except Exception as exc:  # noqa: BLE001 - checked below
            result["exc"] = exc

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    thread.join(5)
    if thread.is_alive():  # it waits for a writer: give it one so that the thread ends
        os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        thread.join(5)
    assert not thread.is_alive() and isinstance(result.get("exc"), PredictionFormatError), result
    msg = result["exc"].cli_message
    assert str(path) in msg and "FIFO" in msg and "\n" not in msg


@pytest.mark.parametrize("line", [
    '{"image_id": "a", "R": ' + "[" * 100_000 + "]" * 100_000 + "}",
    '{"image_id": "a", "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "score": ' + "9" * 5000 + "}",
    "[" * 100_000 + "]" * 100_000,
], ids=["deep R", "5000-digit number", "deep array"])
def test_hostile_json_is_a_problem_of_its_line(tmp_path, line):
    path = tmp_path / "p.jsonl"
    path.write_text(json.dumps({"image_id": "ok", "R": _EYE}) + "\n" + line + "\n")
    _refused_in_one_line(path, 2)
