"""``acciturn experiment method``: the output-folder rules, AUROC, and (slow) a tiny end-to-end run
through the real builders, trainer, calibration and held-out evaluation."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from acciturn_data.outputs import OutputError
from builders.experiment import (_DEPENDS, _ENTRIES, _OUTPUTS, MARKER, STEP_TABLE, STEPS, THRESHOLDS, _prepare, auroc,
                                 settings_for, stale_steps)

ROOT = Path(__file__).resolve().parents[1]


def test_auroc_ranks_positives_above_negatives():
    assert auroc([30, 40, 2, 3], [True, True, False, False]) == 1.0
    assert auroc([1, 2, 30, 40], [True, True, False, False]) == 0.0
    assert auroc([5, 5, 5, 5], [True, False, True, False]) == 0.5
    assert auroc([20, 3, 8, 9], [True, False, True, False]) == 0.75
    assert auroc([1, 2], [False, False]) is None


def test_settings_sizes_and_overrides():
    s = settings_for("small")
    assert s["recipe"]["n_instances"] >= 30 and settings_for("full")["recipe"]["n_instances"] >= 150 and s["heldout"]["n_test"] >= 300 and s["corrupt"]["share"] == 0.3
    assert s["thresholds"] == [None, 30.0, 15.0, 7.0]
    assert settings_for("tiny", {"corrupt": {"share": 0.0}})["corrupt"] == {"share": 0.0, "seed": 0}
    with pytest.raises(ValueError, match="unknown size 'huge'"):
        settings_for("huge")
    with pytest.raises(ValueError, match=r"experiment settings \(tiny\): stage3: unknown key; did you mean 'stage[12]'"):
        settings_for("tiny", {"stage3": {}})


def test_output_folder_foreign_refused_other_settings_need_overwrite(tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(OutputError, match="not an experiment folder"):
        _prepare(foreign, settings_for("tiny"), overwrite=True)
    assert (foreign / "thesis.tex").read_text() == "keep me"

    out = tmp_path / "exp"
    marker = _prepare(out, settings_for("tiny"), overwrite=False)
    assert marker["done"] == {} and json.loads((out / MARKER).read_text())["experiment"] == "method"
    (out / "heldout").mkdir()
    marker["done"]["heldout"] = {"s": 1.0}
    (out / MARKER).write_text(json.dumps(marker))
    assert _prepare(out, settings_for("tiny"), overwrite=False)["done"] == {"heldout": {"s": 1.0}}  # resumed
    other = settings_for("tiny", {"corrupt": {"share": 0.0}})
    with pytest.raises(OutputError, match="other settings; pass --overwrite"):
        _prepare(out, other, overwrite=False)
    (out / "notes.txt").write_text("mine")  # a file the experiment does not write: never replaced
    with pytest.raises(OutputError, match="holds notes.txt"):
        _prepare(out, other, overwrite=True)
    (out / "notes.txt").unlink()
    # a new corruption setting redoes the build and what follows; the held-out images are kept
    (out / "release").mkdir()
    marker = json.loads((out / MARKER).read_text())
    marker["done"]["build"] = {"s": 2.0}
    (out / MARKER).write_text(json.dumps(marker))
    assert _prepare(out, other, overwrite=True)["done"] == {"heldout": {"s": 1.0}}
    assert (out / "heldout").is_dir() and not (out / "release").exists()


def test_stale_steps_follow_the_dependencies():
    base = settings_for("tiny")
    stage2 = [s for s in STEPS if s.startswith("stage2-")]
    assert stale_steps(base, base) == []
    assert stale_steps(base, settings_for("tiny", {"stage2": {"epochs": 2}})) == stage2 + ["evaluate", "report"]
    assert stale_steps(base, settings_for("tiny", {"stage1": {"epochs": 2}})) == ["stage1", "calibrate"] + stage2 + [
        "evaluate", "report"]
    assert stale_steps(base, settings_for("tiny", {"heldout": {"n_test": 5}})) == ["heldout", "evaluate", "report"]
    assert stale_steps(base, settings_for("small")) == list(STEPS)


def test_the_step_tables_come_from_one_table():
    assert STEPS == tuple(s.name for s in STEP_TABLE) and len(set(STEPS)) == len(STEPS)
    assert [s for s in STEPS if s.startswith("stage2-")] == [f"stage2-{'none' if t is None else int(t)}" for t in THRESHOLDS]
    for k, step in enumerate(STEP_TABLE):
        assert set(step.inputs) <= set(STEPS[:k]), step  # a step reads only steps before it
        assert _DEPENDS[step.name] == (step.sections, step.inputs) and _OUTPUTS[step.name] == step.outputs
    outputs = [name for s in STEP_TABLE for name in s.outputs]
    assert len(outputs) == len(set(outputs))  # no entry is written by two steps
    assert _ENTRIES == {MARKER, "experiment.log", *outputs}
    assert {"report.json", "report.md", "cali_err_hist.png", "stage1", "eval"} <= _ENTRIES


def test_cli_errors_are_one_line(tmp_path):
    (tmp_path / "x.txt").write_text("")
    r = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "experiment", "method", "--size", "tiny",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "not an experiment folder" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_tiny_experiment_end_to_end(tmp_path):
    """The whole chain on 4 tiny clips: every step runs, the report and plots are written, a
    rerun resumes without redoing anything."""
    out = tmp_path / "exp"
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "experiment", "method", "--size", "tiny",
                        "--out", str(out)], capture_output=True, text=True, timeout=900, cwd=tmp_path)
    took = time.perf_counter() - t
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert set(json.loads((out / MARKER).read_text())["done"]) == set(STEPS)
    names = {m["model"] for m in report["models"]}
    assert "stage1" in names and "stage2-none" in names
    for m in report["models"]:
        assert m["heldout_n"] == 12 and 0 <= m["heldout_acc_at_30"] <= 1
    assert report["clips"]["train_ok"] >= 1
    for png in ("error_cdf.png", "acc_vs_max_cali_err.png", "cali_err_hist.png", "azimuth.png"):
        assert (out / png).stat().st_size > 1000
    assert "Method experiment (tiny)" in (out / "report.md").read_text()
    manifest = json.loads((out / "release-calibrated" / "manifest.json").read_text())
    assert manifest["build"]["config"]["corruption"]["settings"]["share"] == 0.5
    print(f"tiny experiment: {took:.0f} s")
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "experiment", "method", "--size", "tiny",
                        "--out", str(out)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert time.perf_counter() - t < took / 2


def test_module_entry_runs_without_an_installed_acciturn(tmp_path):
    """A checkout on PYTHONPATH only (a GPU machine: no entry points) runs the same command."""
    (tmp_path / "x.txt").write_text("")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "builders.experiment", "method", "--size", "tiny", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "not an experiment folder" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    h = subprocess.run([sys.executable, "-m", "builders.experiment", "method", "--help"], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env=env)
    assert h.returncode == 0 and h.stdout.startswith("usage: python -m builders.experiment")
