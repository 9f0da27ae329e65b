"""Stage-1 pair flip and appearance augmentation: label rules by projection, pixels, training."""

import json

import numpy as np
import pytest
from PIL import Image

torch = pytest.importorskip("torch")

from acciturn_data import so3  # noqa: E402
from acciturn_data.baseline.data import MIRROR, appearance, flip_pair  # noqa: E402
from acciturn_data.baseline.train import RUN_CONFIG, TrainConfig, load_checkpoint, train  # noqa: E402
from acciturn_data.errors import ConfigError  # noqa: E402
from helpers import tiny_train  # noqa: E402

TINY = tiny_train(checkpoint_every=2)


def _project(R, X):
    x = X @ R.T + [0, 0, 8.0]  # camera-from-object, object 8 units in front
    return x[:, :2] / x[:, 2:]  # principal point at the centre


def test_pair_flip_rotations_match_the_mirrored_images():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 3))
    R_a, R_b = so3.random_rotations(2, rng)
    blank = Image.new("RGB", (8, 8))
    _, _, Fa, Fb = flip_pair(blank, blank, R_a, R_b)
    for R, F in ((R_a, Fa), (R_b, Fb)):
        assert np.allclose(F @ F.T, np.eye(3)) and np.isclose(np.linalg.det(F), 1.0)
        # the mirrored object (M X, same as X for a symmetric one) under M R M is the mirrored image
        np.testing.assert_allclose(_project(F, X @ MIRROR), _project(R, X) * [-1, 1], atol=1e-12)
    np.testing.assert_allclose(Fa @ Fb.T, MIRROR @ (R_a @ R_b.T) @ MIRROR, atol=1e-12)
    assert so3.angle_of(Fa @ Fb.T) == pytest.approx(so3.angle_of(R_a @ R_b.T))


def test_flip_pair_mirrors_the_pixels():
    a = Image.fromarray(np.arange(48, dtype=np.uint8).reshape(4, 4, 3))
    fa, _, _, _ = flip_pair(a, a, np.eye(3), np.eye(3))
    assert np.array_equal(np.asarray(fa), np.asarray(a)[:, ::-1])


def test_random_background_keeps_the_object_and_jitter_changes_colours():
    image = Image.new("RGB", (32, 32), (200, 30, 30))
    m = np.zeros((32, 32), np.uint8)
    m[8:24, 8:24] = 255
    mask = Image.fromarray(m, "L")
    out = np.asarray(appearance(image, mask, np.random.default_rng(1), 0.0, "random"))
    assert (out[m == 255] == [200, 30, 30]).all()
    assert (out[m == 0] != [200, 30, 30]).any(axis=-1).mean() > 0.9
    again = np.asarray(appearance(image, mask, np.random.default_rng(1), 0.0, "random"))
    assert np.array_equal(out, again)  # seeded
    assert np.array_equal(np.asarray(appearance(image, None, np.random.default_rng(1), 0.0, "random")), np.asarray(image))
    jittered = np.asarray(appearance(image, mask, np.random.default_rng(2), 0.4, "keep")).astype(int)
    assert np.abs(jittered - [200, 30, 30]).max() > 10
    with pytest.raises(ValueError, match="background"):
        appearance(image, mask, np.random.default_rng(0), 0.0, "noise")


def test_stage1_trains_with_augmentation_and_older_runs_still_resume(release, tmp_path):
    cfg = TrainConfig(**dict(TINY, pair_flip=True, color_jitter=0.3, background="random"))
    model, state = load_checkpoint(train("stage1", str(release), tmp_path / "aug", cfg))
    assert state["stage"] == "stage1"
    rows = (tmp_path / "aug" / "metrics.csv").read_text().splitlines()[1:]
    assert len(rows) == 3 and all(np.isfinite(float(r.split(",")[3])) for r in rows)
    # a run recorded before these settings existed resumes while they keep their defaults
    plain = TrainConfig(**dict(TINY, epochs=2))
    run = tmp_path / "plain"
    train("stage1", str(release), run, TrainConfig(**TINY))
    record = json.loads((run / RUN_CONFIG).read_text())
    for key in ("pair_flip", "color_jitter", "background"):
        record.pop(key)
    record["epochs"] = 2
    (run / RUN_CONFIG).write_text(json.dumps(record))
    train("stage1", str(release), run, plain, resume=True)  # no RunMismatchError
    with pytest.raises(ConfigError, match="background"):
        TrainConfig.checked({"background": "noise"})
