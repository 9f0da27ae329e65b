"""What SfM spends its time on: SIFT detects on images of at most ``sift_max_image_size`` px
with keypoints in the image's own pixels, and :func:`largest_linked_set` bounds what a mapping
of the sequential matches can register. The fallback that skips a sequential mapping which
cannot win runs on templeRing (its next-10 matches link at most 19 of 47 views), in the slow
``tests/test_unknown_intrinsics.py::test_middlebury_rings_without_intrinsics``."""

import pytest

from builders.sfm.job import SfmOptions


def test_sift_on_a_large_image_keeps_its_own_pixels(tmp_path):
    """Detection on the image resized to ``sift_max_image_size``; keypoints come back in the
    image's pixels (they span the whole 1024 px image), and the sequential matches of a turning
    render link every frame."""
    pytest.importorskip("pycolmap")
    pytest.importorskip("pybullet")
    import numpy as np
    from PIL import Image

    from builders.intrinsics import source_camera
    from builders.sfm.database import fresh_database, largest_linked_set, open_database
    from builders.sfm.features import extract_features
    from builders.sfm.frames import work_frame
    from builders.synthetic import SyntheticClipSpec, render_clip

    src = render_clip(SyntheticClipSpec("box", mesh="box", texture="photo:chelsea", frames=6, image_size=256,
                                        deg_per_frame=4.0, seed=1), tmp_path / "box") / "frames"
    big = tmp_path / "big"
    big.mkdir()
    names = sorted(p.name for p in src.iterdir())
    for name in names:
        Image.open(src / name).resize((1024, 1024), Image.BICUBIC).save(big / name)
    frame = work_frame(source_camera(1024, 1024), None)
    db_path = fresh_database(tmp_path / "sfm")
    opts = SfmOptions(sift_max_image_size=512)
    match = extract_features(db_path, big, names, frame.camera, opts, None, None, tmp_path / "sfm")
    with open_database(db_path) as db:
        kp = np.concatenate([np.asarray(db.read_keypoints(im.image_id))[:, :2] for im in db.read_all_images()])
    assert kp[:, 0].max() > 700 and kp[:, 1].max() > 700, kp.max(0)
    match("sequential")
    assert largest_linked_set(db_path) == len(names)
