"""segmenter: maskrcnn gets its weights like torchvision (torch hub cache, downloaded on first
use) and, offline, fails with the path it expected. No network: the cache is a temporary hub dir."""

import pytest

torch = pytest.importorskip("torch")
torchvision = pytest.importorskip("torchvision")

from acciturn_data.errors import MissingDataError, OfflineError  # noqa: E402
from acciturn_data.torch import hub_weights_file  # noqa: E402
from builders.segment import maskrcnn, maskrcnn_model  # noqa: E402

WEIGHTS = torchvision.models.detection.MaskRCNN_ResNet50_FPN_Weights.COCO_V1


@pytest.fixture
def hub(tmp_path, monkeypatch):
    before = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    yield tmp_path / "hub"
    torch.hub.set_dir(before)


@pytest.mark.parametrize("switch", ["ACCITURN_OFFLINE", "HF_HUB_OFFLINE"])
def test_offline_without_cached_weights_names_the_expected_file(hub, monkeypatch, switch):
    monkeypatch.setenv(switch, "1")
    expected = hub / "checkpoints" / "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth"
    assert hub_weights_file(WEIGHTS) == expected
    with pytest.raises(OfflineError, match=rf"not in the torch hub cache \({expected}\) and downloads are off"):
        maskrcnn([], "car")
    assert issubclass(OfflineError, FileNotFoundError)
    with pytest.raises(MissingDataError, match="nowhere.pth: weights file not found"):
        maskrcnn_model(str(hub / "nowhere.pth"))


def test_weights_in_the_torch_hub_cache_are_used(hub, monkeypatch):
    monkeypatch.setenv("ACCITURN_OFFLINE", "1")  # a cache hit needs no network
    torch.manual_seed(0)
    net = torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91)
    path = hub_weights_file(WEIGHTS)
    path.parent.mkdir(parents=True)
    torch.save(net.state_dict(), path)
    model = maskrcnn_model()
    assert not model.training
    for name, value in net.state_dict().items():
        assert torch.equal(model.state_dict()[name], value), name
