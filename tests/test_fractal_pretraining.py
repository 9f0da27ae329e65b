"""Formula-driven backbone pretraining (FractalDB-style): the categories are what the paper
describes, the bank is reproducible from its seed, the classifier learns, and the checkpoint is
an ``init=`` of stage 1 and stage 2 whose backbone arrives intact."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from acciturn_data.baseline.fractals import (FractalOptions, fill_rate, image_bank, pretrain,  # noqa: E402
                                             sample_category)
from acciturn_data.baseline.models import build_model  # noqa: E402
from acciturn_data.errors import CheckpointError, ConfigError  # noqa: E402


def test_categories_are_contractive_systems_that_fill_their_box():
    rng = np.random.default_rng(3)
    for _ in range(5):
        system = sample_category(rng, 0.15)
        assert 2 <= len(system) <= 8 and system.shape[1] == 6
        A = system[:, :4].reshape(-1, 2, 2)
        assert np.linalg.norm(A, ord=2, axis=(1, 2)).max() < 1.0
        assert fill_rate(system, np.random.default_rng(0)) >= 0.1  # another chaos game, same attractor


def test_the_bank_is_drawn_from_its_seed():
    opts = FractalOptions(classes=3, instances=4, image_size=32)
    a, la = image_bank(opts)
    b, _ = image_bank(opts)
    c, _ = image_bank(FractalOptions(classes=3, instances=4, image_size=32, seed=1))
    assert a.shape == (12, 32, 32, 3) and a.dtype == np.uint8 and la.tolist() == [0] * 4 + [1] * 4 + [2] * 4
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # every image draws its fractal: bright points on a dark background, instances differ
    assert all((im.max(axis=2) >= 80).mean() > 0.02 for im in a)
    assert not np.array_equal(a[0], a[1])


def test_bad_options_are_one_line_config_errors():
    with pytest.raises(ConfigError, match="classes"):
        FractalOptions(classes=0)
    with pytest.raises(ConfigError, match="backbone"):
        FractalOptions(backbone="vgg")


def test_pretraining_learns_and_its_backbone_initialises_both_stages(tmp_path):
    opts = FractalOptions(classes=4, instances=8, image_size=32, steps=30, batch_size=16, lr=3e-3)
    ck = pretrain(tmp_path / "run", opts)
    state = torch.load(ck, weights_only=True)
    assert state["stage"] == "fractaldb" and state["config"]["classes"] == 4
    assert state["accuracy"] > 0.5  # four classes: chance is 0.25
    assert pretrain(tmp_path / "run", opts) == ck  # a finished run is returned as it is
    for stage in ("stage1", "stage2"):
        net = build_model(stage, "resnet18-narrow", str(ck))
        for key, value in net.backbone.state_dict().items():
            assert torch.equal(value, state["model"][f"backbone.{key}"]), key
    with pytest.raises(CheckpointError, match="pretrained for backbone 'resnet18-narrow'"):
        build_model("stage1", "resnet18", str(ck))
