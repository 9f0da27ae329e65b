"""QA judges a clip's steps between the frames as sampled, not between source frame numbers: a
clip read with a ``stride`` (or spread by ``max_frames``) has neighbours several source frames
apart, more than QA's largest judged gap, and its turn must still be measured and checked."""

import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("pybullet")

from builders.clips import Clip  # noqa: E402
from builders.pipeline import BuildConfig, process_clip  # noqa: E402
from builders.synthetic import SyntheticClipSpec, render_clip  # noqa: E402


def test_a_strided_clip_is_judged_step_by_step(tmp_path):
    spec = SyntheticClipSpec("box", mesh="box", texture="photo:chelsea", frames=80, image_size=160, deg_per_frame=2.0,
                             seed=1)
    frames = render_clip(spec, tmp_path / "render") / "frames"
    r = process_clip(Clip("box", str(frames), stride=5), tmp_path / "work",
                     BuildConfig.from_dict({"crop_size": 128, "sfm": {"num_threads": 1}}))
    assert r["status"] == "ok", r["reason"]
    assert r["num_source_frames"] == 16
    qa = r["qa"]
    # 5 source frames of 2° between sampled neighbours: steps of 10°, 150° over the clip
    assert qa["median_step_deg"] == pytest.approx(10.0, abs=1.5), qa
    assert qa["turn_span_deg"] == pytest.approx(150.0, abs=20.0), qa
    assert qa["turn_path_ratio"] is not None and qa["turn_path_ratio"] > 0.85, qa
