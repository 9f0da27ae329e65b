"""The evaluator as a new user drives it: --out optional, an unknown benchmark named first, pair
ids in per_image.csv, the plots that are made, gt:N items kept out of the scored set."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import acciturn_data
from acciturn_data import so3
from acciturn_data.cli import main
from acciturn_data.eval import evaluate, write_rotations

ROOT = Path(__file__).resolve().parents[1]


def _custom(tmp_path, n=20):
    rng = np.random.default_rng(0)
    R = so3.random_rotations(n, rng)
    ids = [f"im{k:03d}" for k in range(n)]
    gt = write_rotations(tmp_path / "gt.jsonl", ids, R)
    Q = so3.random_rotations(1, rng)[0]
    pred = write_rotations(tmp_path / "pred.jsonl", ids, R @ Q.T)  # a model in another global frame
    return gt, pred


def test_out_is_optional_and_unknown_benchmark_comes_first(cli, tmp_path):
    gt, pred = _custom(tmp_path)
    rc, out, err = cli("eval", "--ground-truth", gt, "--predictions", pred, "--bootstrap", "0")
    assert rc == 0 and "no report written" in out and "(n=20) items scored" in out, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt.jsonl", "pred.jsonl"]
    rc, _, err = cli("eval", "--benchmark", "pascal3d-car-vocc")
    assert rc == 2 and err.count("\n") == 0 and "unknown benchmark 'pascal3d-car-vocc'" in err and "pascal3d-car-voc" in err
    parser_help = main.__globals__["build_parser"]().format_help()
    assert "COMMAND" in parser_help


def test_gt_calibration_rows_are_not_scored(tmp_path):
    gt, pred = _custom(tmp_path)
    rep = evaluate(pred, ground_truth=gt, calibrate_on="gt:5", bootstrap=0, out=tmp_path / "rep")
    assert rep["metrics"]["n"] == 15 and rep["benchmark"]["n_items"] == 15 and rep["calibration"]["n"] == 5
    assert rep["metrics"]["median_deg"] < 1e-6  # the global frame is recovered from the 5 others
    scored = [r["id"] for r in csv.DictReader(open(tmp_path / "rep" / "per_image.csv"))]
    assert len(scored) == 15 and "5 other items used only for calibration" in (tmp_path / "rep" / "report.md").read_text()
    with pytest.raises(ValueError, match="leave none to score"):
        evaluate(pred, ground_truth=gt, calibrate_on="gt:20", bootstrap=0)


def test_relative_pairs_name_both_images_and_plots_match_the_files(release, tmp_path):
    ds = acciturn_data.load(release, split="test")
    pred = write_rotations(tmp_path / "p.jsonl", ds.keys, ds.R_sfm())
    rep = evaluate(pred, benchmark="turntable-heldout", data=str(release), bootstrap=0, out=tmp_path / "rep")
    rows = list(csv.DictReader(open(tmp_path / "rep" / "per_image.csv")))
    assert len(rows) == rep["metrics"]["n"] > 0 and set(rows[0]) == {"id_i", "id_j", "error_deg"}
    for r in rows:
        assert r["id_i"] in ds.keys and r["id_j"] in ds.keys and r["id_i"].split("__")[0] == r["id_j"].split("__")[0]
    made = {p.name for p in (tmp_path / "rep").iterdir()}
    assert set(rep["files"]) == made and "error_cdf.png" in made and "error_vs_azimuth.png" not in made
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["files"] == rep["files"]


def test_benchmark_docs_say_what_turntable_heldout_scores_and_when_plots_are_made():
    text = (ROOT / "docs" / "benchmark.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| `turntable-heldout`"))
    assert "R_sfm" in row
    assert "error_vs_azimuth.png" in text and "not for `turntable-heldout`" in text
    assert "id_i" in text and "gt:N" in text and "not scored" in text
