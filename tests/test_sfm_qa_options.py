"""SfM judges its camera by the build's QA settings (``SfmJob.qa``), not by QA's defaults: the
restart decision and the fixed-focal refit move with ``qa.max_fov_deg`` and
``qa.fixed_focal_factor`` as the QA verdict does."""

import json

import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from builders.clips import Clip  # noqa: E402
from builders.intrinsics import source_camera  # noqa: E402
from builders.pipeline import BuildConfig, process_clip  # noqa: E402
from builders.qa import QAOptions  # noqa: E402
from builders.sfm import SfmJob, SfmOptions  # noqa: E402
from builders.synthetic import SyntheticClipSpec, render_clip  # noqa: E402


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    spec = SyntheticClipSpec("box", mesh="box", texture="photo:chelsea", frames=24, image_size=160, deg_per_frame=5.0,
                             seed=1)
    return Clip("box", str(render_clip(spec, tmp_path_factory.mktemp("qa-options") / "box") / "frames"))


def _camera(clip, work, **qa):
    """The SfM camera record of a build of ``clip`` whose recipe sets ``qa``."""
    r = process_clip(clip, work, BuildConfig.from_dict({"crop_size": 128, "sfm": {"num_threads": 1}, "qa": qa}))
    assert r["status"] != "failed", r["reason"]
    return r["camera"]


def _restarted(camera) -> bool:
    return any(a["start"].startswith("restart-fov") for a in camera["attempts"])


def _refit_factor(camera) -> float:
    ratio = camera["checks"]["fixed_focal_px"] / camera["focal_refined_px"]
    return max(ratio, 1 / ratio)


@pytest.fixture(scope="module")
def default(clip, tmp_path_factory):
    return _camera(clip, tmp_path_factory.mktemp("qa-default"))


def test_the_job_carries_its_qa_settings_as_plain_json(tmp_path):
    qa = QAOptions(max_fov_deg=60.0, fixed_focal_factor=2.0)
    job = SfmJob(tmp_path, ["a.png"], source_camera(160, 160), tmp_path / "sfm", SfmOptions(), qa=qa)
    d = json.loads(json.dumps(job.to_dict()))
    assert d == job.to_dict()
    assert SfmJob.from_dict(d).qa == qa
    assert SfmJob.from_dict(SfmJob(tmp_path, [], source_camera(8, 8), tmp_path).to_dict()).qa == QAOptions()


def test_a_narrower_fov_range_makes_sfm_restart(default, clip, tmp_path):
    assert not _restarted(default), default["attempts"]  # the default range accepts the camera
    narrow = _camera(clip, tmp_path, max_fov_deg=default["checks"]["fov_deg"] - 5.0)  # this recipe's QA rejects it
    assert _restarted(narrow), narrow["attempts"]


def test_the_fixed_focal_refit_uses_the_builds_factor(default, clip, tmp_path):
    assert _refit_factor(default) == pytest.approx(1.5, rel=1e-6)
    assert _refit_factor(_camera(clip, tmp_path, fixed_focal_factor=2.0)) == pytest.approx(2.0, rel=1e-6)
