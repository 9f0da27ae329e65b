"""Stage-1 options: the turn-axis prior (the object's up axis in the camera is its clip's SfM
turn axis) and groups of frames of one clip (``frames_per_clip``)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from acciturn_data import so3  # noqa: E402
from acciturn_data.baseline.data import MIRROR, turn_up_vectors  # noqa: E402
from acciturn_data.baseline.losses import upright_loss  # noqa: E402
from acciturn_data.baseline.stages import PairItems  # noqa: E402
from acciturn_data.baseline.train import TrainConfig, train  # noqa: E402
from acciturn_data.errors import ConfigError  # noqa: E402
from acciturn_data.testing import make_release  # noqa: E402
from helpers import tiny_train  # noqa: E402


def test_turn_up_vectors_are_the_object_up_axis_in_each_camera_whatever_the_sfm_frame():
    rng = np.random.default_rng(2)
    R_gt, R_sfm, vids = [], [], []
    for k in range(3):
        az = np.linspace(-100, 150, 20)
        R = so3.euler_to_matrix(az, np.full(20, 10.0 * k), np.zeros(20), degrees=True)
        R_gt.append(R)
        R_sfm.append(R @ so3.random_rotations(1, rng)[0])
        vids += [f"clip{k}"] * 20
    R_gt, R_sfm = np.concatenate(R_gt), np.concatenate(R_sfm)
    still = np.repeat(R_sfm[:1], 5, 0)  # a clip that does not turn has no axis
    up = turn_up_vectors(np.concatenate([R_sfm, still]), vids + ["still"] * 5)
    np.testing.assert_allclose(up[:60], R_gt[:, :, 2], atol=1e-9)  # R_gt e_z: object up in the camera
    assert np.isnan(up[60:]).all()
    R_hat = torch.from_numpy(R_gt)
    assert upright_loss(R_hat, torch.from_numpy(up[:60])).item() < 2e-3
    tilted = R_hat @ torch.from_numpy(so3.rot_x(np.radians(20.0)))
    assert np.degrees(upright_loss(tilted, torch.from_numpy(up[:60])).item()) == pytest.approx(20.0, abs=1e-3)
    assert upright_loss(R_hat[:5], torch.from_numpy(up[60:])).item() == 0.0


def test_mirrored_pairs_carry_the_mirrored_up_vectors(tmp_path):
    rel = make_release(tmp_path / "rel", videos=4, frames=8, seed=0, image_size=32, calibrated=False)
    import acciturn_data

    ds = acciturn_data.load(split="train", source=str(rel))
    pairs = np.array([[i, i + 1] for i in range(0, 6)])
    cfg = TrainConfig(**tiny_train(pair_flip=True, upright_weight=1.0))
    items = PairItems(ds, pairs, cfg, epoch=0)
    up = turn_up_vectors(ds.R_sfm(), ds.video_ids)
    flipped = 0
    for k, (i, j) in enumerate(pairs):
        _, _, Ra, Rb, ua, ub = items[k]
        was_flipped = not np.allclose(Ra.numpy(), ds[int(i)]["R_sfm"], atol=1e-6)
        flipped += was_flipped
        want_a, want_b = (MIRROR @ up[i], MIRROR @ up[j]) if was_flipped else (up[i], up[j])
        np.testing.assert_allclose(ua.numpy(), want_a, atol=1e-6)
        np.testing.assert_allclose(ub.numpy(), want_b, atol=1e-6)
    assert 0 < flipped < len(pairs)


def test_settings_are_checked():
    with pytest.raises(ConfigError, match="upright_weight"):
        TrainConfig.checked(tiny_train(upright_weight=float("nan")))
    with pytest.raises(ConfigError, match="frames_per_clip"):
        TrainConfig.checked(tiny_train(frames_per_clip=1))


def test_stage1_trains_with_the_turn_axis_prior_and_records_it(tmp_path):
    import json

    rel = make_release(tmp_path / "rel", videos=4, frames=8, seed=0, image_size=32, calibrated=False)
    cfg = TrainConfig(**tiny_train(epochs=1, steps_per_epoch=2, upright_weight=0.5))
    ck = train("stage1", str(rel), tmp_path / "run", cfg)
    record = json.loads((tmp_path / "run" / "config.json").read_text())
    assert record["upright_weight"] == 0.5 and record["frames_per_clip"] == 2
    losses = [float(line.split(",")[3]) for line in (tmp_path / "run" / "metrics.csv").read_text().splitlines()[1:]]
    assert len(losses) == 2 and all(np.isfinite(losses))
    assert ck.is_file()


def test_clip_groups_are_distinct_frames_of_one_clip_and_seeded():
    from acciturn_data.baseline.stages import clip_groups

    vids = ["a"] * 10 + ["b"] * 7 + ["c"] * 3  # c is shorter than a group
    g = clip_groups(vids, 4, None, seed=0, epoch=0)
    assert g.shape == (10 // 4 + 7 // 4, 4)
    for row in g:
        assert len(set(row.tolist())) == 4 and len({vids[i] for i in row}) == 1
    np.testing.assert_array_equal(g, clip_groups(vids, 4, None, seed=0, epoch=0))
    assert not np.array_equal(g, clip_groups(vids, 4, None, seed=0, epoch=1))
    assert clip_groups(vids, 4, 5, seed=0, epoch=0).shape == (10, 4)


def test_groups_train_every_pair_of_a_group(tmp_path):
    """frames_per_clip=4: items are (4, 3, S, S) crops of one clip; the loss of a group whose
    predictions are right up to one rotation is ~0 and is not for a wrong one."""
    from acciturn_data.baseline.stages import Stage1

    rel = make_release(tmp_path / "rel", videos=3, frames=8, seed=0, image_size=32, calibrated=False)
    cfg = TrainConfig(**tiny_train(frames_per_clip=4, batch_size=2, epochs=1, steps_per_epoch=2, pair_flip=True))
    ck = train("stage1", str(rel), tmp_path / "run", cfg)
    assert ck.is_file()
    import acciturn_data

    ds = acciturn_data.load(split="train", source=str(rel))
    stage = Stage1()
    order = stage.epoch_order(stage.sampler(ds, cfg), 0)
    x, R, up = stage.items(ds, order, cfg, 0)[0]
    assert x.shape == (4, 3, cfg.image_size, cfg.image_size) and R.shape == (4, 3, 3) and up.shape == (4, 3)
    S = torch.from_numpy(so3.random_rotations(1, np.random.default_rng(0))[0]).float()

    class Fixed(torch.nn.Module):  # outputs the 6D form of given rotations, whatever the images
        def __init__(self, rotations):
            super().__init__()
            self.out = torch.cat([rotations[:, :, 0], rotations[:, :, 1]], 1)

        def forward(self, images):
            return self.out

    batch = [x[None], R[None], up[None]]
    assert stage.loss(Fixed(R @ S), batch, cfg)[0].item() < 2e-3  # right up to a frame
    wrong = R @ torch.from_numpy(so3.rot_x(np.linspace(0, 2, 4))).float()
    assert stage.loss(Fixed(wrong), batch, cfg)[0].item() > 0.1


def test_cosine_schedule_falls_from_lr_to_zero_and_a_run_records_it(tmp_path):
    import json

    from acciturn_data.baseline.train import cosine_lr

    assert cosine_lr(1e-3, 0, 100) == pytest.approx(1e-3)
    assert cosine_lr(1e-3, 50, 100) == pytest.approx(5e-4)
    assert cosine_lr(1e-3, 100, 100) == pytest.approx(0.0, abs=1e-12)
    rel = make_release(tmp_path / "rel", videos=3, frames=6, seed=0, image_size=32, calibrated=False)
    cfg = TrainConfig(**tiny_train(epochs=2, steps_per_epoch=2, lr_schedule="cosine"))
    train("stage1", str(rel), tmp_path / "run", cfg)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["lr_schedule"] == "cosine"
    with pytest.raises(ConfigError, match="lr_schedule"):
        TrainConfig.checked(tiny_train(lr_schedule="step"))
