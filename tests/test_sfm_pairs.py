"""The exhaustive fallback's pair screen (:mod:`builders.sfm.pairs`): the pairs it leaves out
are the ones that do not match, on real SIFT features of a render turning a whole revolution."""

import numpy as np
import pytest

from builders.sfm.job import SfmOptions
from builders.sfm.pairs import agreeing_features, feature_sample


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_samples_agree_on_the_features_they_share_and_not_on_others():
    rng = np.random.default_rng(0)
    a = _unit(rng.random((300, 128)).astype(np.float32) ** 4)
    shared = a[:120] + 0.01 * rng.normal(size=(120, 128)).astype(np.float32)
    b = _unit(np.concatenate([shared, rng.random((180, 128)).astype(np.float32) ** 4]))
    assert 110 <= agreeing_features(a, b) <= 120
    assert agreeing_features(a, _unit(rng.random((300, 128)).astype(np.float32) ** 4)) < 10
    assert agreeing_features(a, b[:1]) == 0  # no second neighbour: no ratio test


def test_the_sample_is_the_largest_scale_keypoints():
    descriptors = np.eye(4, dtype=np.float32)
    affine = np.array([[0, 0, 1, 0, 0, 1], [0, 0, 3, 0, 0, 3], [0, 0, 2, 0, 0, 2], [0, 0, 0.5, 0, 0, 0.5]], float)
    assert feature_sample(affine, descriptors, 2).argmax(axis=1).tolist() == [1, 2]
    scaled = np.array([[0, 0, 1, 0], [0, 0, 3, 0], [0, 0, 2, 0], [0, 0, 0.5, 0]], float)
    assert feature_sample(scaled, descriptors, 3).argmax(axis=1).tolist() == [1, 2, 0]


def test_the_screen_keeps_every_pair_that_matches_well_and_skips_most_that_do_not(tmp_path):
    pytest.importorskip("pycolmap")
    pytest.importorskip("pybullet")
    from builders.intrinsics import source_camera
    from builders.sfm.database import copy_database, fresh_database, open_database
    from builders.sfm.features import extract_features, image_pairs
    from builders.sfm.frames import work_frame
    from builders.sfm.pairs import likely_pairs
    from builders.synthetic import SyntheticClipSpec, render_clip

    import pycolmap

    src = render_clip(SyntheticClipSpec("duck", mesh="duck", texture="photo:astronaut", frames=24, image_size=192,
                                        background="plain:0,0,0", deg_per_frame=15.0, seed=1),
                      tmp_path / "duck") / "frames"
    names = sorted(p.name for p in src.iterdir())
    frame = work_frame(source_camera(192, 192), None)
    work = tmp_path / "sfm"
    db_path = fresh_database(work)
    screened = SfmOptions(overlap=2)
    match = extract_features(db_path, src, names, frame.camera, screened, None, None, work)
    match("sequential")
    full_db = copy_database(db_path, tmp_path / "full.db")
    options = pycolmap.FeatureMatchingOptions()
    options.use_gpu = False
    pycolmap.match_exhaustive(full_db, matching_options=options, device=pycolmap.Device.cpu)
    match("exhaustive")

    def inliers(path):
        with open_database(path) as db:
            ids = {im.image_id: im.name for im in db.read_all_images()}
            pair_ids, geoms = db.read_two_view_geometries()
        return {tuple(sorted(ids[i] for i in pycolmap.pair_id_to_image_pair(p))): len(g.inlier_matches)
                for p, g in zip(pair_ids, geoms)}

    full, kept = inliers(full_db), inliers(db_path)
    verified = {pair for pair, n in full.items() if n >= 15}  # what the mapper uses
    assert len(verified) > 20 and verified <= {pair for pair, n in kept.items() if n >= 15}, sorted(verified - set(kept))
    far = [pair for pair in image_pairs(names, "exhaustive", 2) if abs(names.index(pair[0]) - names.index(pair[1])) > 2]
    chosen = likely_pairs(db_path, far, screened)
    assert len(chosen) < 0.7 * len(far), (len(chosen), len(far))
    assert set(chosen) >= {p for p in far if tuple(sorted(p)) in verified}
