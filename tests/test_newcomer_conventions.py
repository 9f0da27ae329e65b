"""One convention each, stated where a newcomer meets it: ``euler_to_matrix`` says its unit at
every call, ``info`` calls a clip well calibrated below 7° (the threshold everywhere else) and
counts clips whose calibration is NaN, ``build --help`` explains every option, a stage-1 run
records only stage-1 settings, ``publish --dry-run`` leaves nothing next to the release, and
``verify`` says what a download folder holds as verify itself read it."""

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import reseal

from acciturn_data import so3
from acciturn_data.cli import build_parser
from acciturn_data.testing import make_release


def test_euler_to_matrix_needs_its_unit():
    with pytest.raises(TypeError, match="degrees"):
        so3.euler_to_matrix(15, 0, 0)
    np.testing.assert_allclose(so3.euler_to_matrix(15, 0, 0, degrees=True),
                               so3.euler_to_matrix(np.radians(15), 0, 0, degrees=False), atol=1e-12)


def _with_nan_clip(root: Path) -> str:
    """Make the first clip's calibration error NaN, in the clip table and the index."""
    videos = pq.read_table(root / "videos.parquet")
    rows = videos.to_pylist()
    rows[0]["cali_err_deg"] = float("nan")
    pq.write_table(pa.Table.from_pylist(rows, schema=videos.schema), root / "videos.parquet")
    index = pq.read_table(root / "index.parquet")
    samples = index.to_pylist()
    for s in samples:
        if s["video_id"] == rows[0]["video_id"]:
            s["cali_err_deg"] = float("nan")
    pq.write_table(pa.Table.from_pylist(samples, schema=index.schema), root / "index.parquet")
    reseal(root)
    return rows[0]["video_id"]


def test_info_legend_says_7_and_counts_clips_not_calibrated(cli, tmp_path):
    rel = make_release(tmp_path / "release", videos=5, frames=4, seed=4)
    rc, out, err = cli("info", rel)
    assert rc == 0, err
    assert "< 7 is well calibrated" in out and "< 10" not in out and "NaN" not in out
    _with_nan_clip(rel)
    rc, out, err = cli("info", rel)
    assert rc == 0, err
    lines = out.splitlines()
    assert "  clips not calibrated (NaN): 1" in lines
    binned = sum(int(line.split(")")[1].split()[0]) for line in lines if line.startswith("  [") and ")" in line)
    assert binned == 4 and any(line.endswith(" of 5") for line in lines)  # in "of N", in no bin, counted apart


def test_build_help_explains_every_option():
    parser = build_parser()
    build = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["build"]
    for action in build._actions:
        assert action.help, action.option_strings or action.dest
    text = build.format_help()
    assert "--workers N" in text and "--out DIR" in text and "ray" in text


def test_a_run_records_only_its_stages_settings_and_older_runs_still_resume(release):
    pytest.importorskip("torch")
    from acciturn_data.baseline.train import TrainConfig, run_differences, run_record

    cfg = TrainConfig()
    one, two = run_record("stage1", str(release), cfg), run_record("stage2", str(release), cfg)
    for key in ("max_cali_err", "flip", "max_inplane_deg"):
        assert key not in one and key in two
    for key in ("pairs", "pair_flip"):
        assert key in one and key not in two
    assert {"lr", "batch_size", "color_jitter", "background", "split"} <= set(one) & set(two)
    older = dict(one, max_cali_err=7.0, flip=True, max_inplane_deg=15.0)  # a stage-1 run recorded before
    assert run_differences(older, one) == []
    assert run_differences(dict(one, lr=1.0), one) == [f"lr: 1.0 -> {cfg.lr!r}"]


def test_publish_dry_run_without_out_stages_in_a_temporary_folder(cli, tmp_path):
    rel = make_release(tmp_path / "release", videos=3, frames=4, seed=1)
    rc, out, err = cli("publish", rel, "--repo", "me/cars", "--dry-run")
    assert rc == 0, err
    staged = Path(out.split("in a temporary folder: ")[1].split(" ")[0])
    try:
        assert sorted(p.name for p in tmp_path.iterdir()) == ["release"]  # nothing next to the release
        assert staged.name.startswith("acciturn-publish-acciturn-fixture-") and (staged / "README.md").is_file()
        assert f"rm -rf {staged}" in out
    finally:
        shutil.rmtree(staged, ignore_errors=True)


def test_verify_note_says_what_the_folder_holds_as_verify_read_it(cli, release, env):
    dest = env / "part"
    rc, _, err = cli("download", release, "--split", "train", "--whole-shards", "--dest", dest)
    assert rc == 0, err
    record = json.loads((dest / "download.json").read_text())
    shard = sorted(k for k in record["files"] if k.startswith("shards/"))[0]
    del record["files"][shard]  # the record calls a shard absent that the folder holds (and verify checks)
    (dest / "download.json").write_text(json.dumps(record))
    import acciturn_data

    full = acciturn_data.open_release(release)
    train = full.select(split="train").num_rows
    other = sorted({s for s, sp in zip(full.index["shard"].to_pylist(), full.index["split"].to_pylist()) if sp != "train"})
    rc, out, err = cli("verify", dest)
    assert rc == 0, err
    assert f"holds {train} of {full.index.num_rows} samples; not held: {len(other)} shard(s) not downloaded" in out, out
    assert shard not in out
