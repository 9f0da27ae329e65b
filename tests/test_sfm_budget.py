"""A clip's SfM has a time budget: past it the clip is recorded "gave up: budget" and the build
goes on, instead of one hopeless clip holding the build."""

import json
import time

import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from builders.clips import Clip  # noqa: E402
from builders.intrinsics import source_camera  # noqa: E402
from builders.pipeline import BuildConfig, process_clip  # noqa: E402
from builders.sfm import SfmJob, SfmOptions, run_sfm_isolated  # noqa: E402
from builders.synthetic import SyntheticClipSpec, render_clip  # noqa: E402


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return render_clip(SyntheticClipSpec("duck", frames=24, image_size=160, deg_per_frame=5.0, seed=2),
                       tmp_path_factory.mktemp("budget") / "duck")


def test_sfm_past_its_budget_gives_up_in_time(clip, tmp_path):
    names = sorted(p.name for p in (clip / "frames").iterdir())
    t = time.perf_counter()
    res = run_sfm_isolated(SfmJob(clip / "frames", names, source_camera(160, 160), tmp_path / "sfm",
                                  SfmOptions(time_budget_s=0.5)))
    elapsed = time.perf_counter() - t
    assert not res.ok and res.reason.startswith("gave up: budget (SfM still running after 0.5 s")
    assert res.timings_s == {"gave_up_after_s": 0.5}
    assert elapsed < 10, elapsed  # killed, not waited for


def test_a_clip_that_gives_up_is_recorded_and_not_redone(clip, tmp_path):
    cfg = BuildConfig.from_dict({"crop_size": 128, "sfm": {"time_budget_s": 0.5}})
    r = process_clip(Clip("duck", str(clip / "frames")), tmp_path / "work", cfg)
    assert r["status"] == "failed" and r["reason"].startswith("gave up: budget")
    saved = json.loads((tmp_path / "work" / "duck" / "result.json").read_text())
    assert saved["reason"] == r["reason"]
    t = time.perf_counter()
    assert process_clip(Clip("duck", str(clip / "frames")), tmp_path / "work", cfg)["reason"] == r["reason"]
    assert time.perf_counter() - t < 1.0  # a finished clip is read back, not run again
