"""The narrow ResNet-18 for small inputs (``backbone="resnet18-narrow"``)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from acciturn_data.baseline.models import BACKBONES, build_model, make_backbone  # noqa: E402
from acciturn_data.baseline.predict import predictor  # noqa: E402
from acciturn_data.baseline.train import TrainConfig, train  # noqa: E402
from acciturn_data.testing import make_release  # noqa: E402
from helpers import tiny_train  # noqa: E402


def test_keeps_more_of_a_small_input_than_resnet18_at_similar_cost():
    net = make_backbone("resnet18-narrow").eval()
    x = torch.randn(2, 3, 48, 48)
    assert net(x).shape == (2, BACKBONES["resnet18-narrow"])
    maps = []
    for block in list(net.children())[3:7]:  # the four stages
        block.register_forward_hook(lambda m, i, o: maps.append(o.shape[-1]))
    net(x)
    assert maps == [24, 12, 6, 3]  # ResNet-18's stem leaves 12, 6, 3, 2
    narrow = sum(p.numel() for p in net.parameters())
    assert narrow < sum(p.numel() for p in make_backbone("resnet18").parameters()) / 3


def test_has_no_imagenet_weights():
    with pytest.raises(ValueError, match="no ImageNet weights"):
        make_backbone("resnet18-narrow", init="imagenet")


def test_trains_and_predicts_from_its_checkpoint(tmp_path):
    rel = make_release(tmp_path / "rel", videos=3, frames=6, seed=0, image_size=32, calibrated=False)
    cfg = TrainConfig(**tiny_train(backbone="resnet18-narrow", epochs=1, steps_per_epoch=2))
    ck = train("stage1", str(rel), tmp_path / "run", cfg)
    fn, stage = predictor(ck)
    import acciturn_data

    ds = acciturn_data.load(split="train", source=str(rel))
    R = fn([ds[0]["image"], ds[1]["image"]])
    assert stage == "stage1" and R.shape == (2, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-5)
    again = build_model("stage1", "resnet18-narrow", str(ck))  # init= a checkpoint of this backbone
    assert isinstance(again, torch.nn.Module)
