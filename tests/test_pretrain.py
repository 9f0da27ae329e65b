"""Label-free pretraining (``acciturn train pretrain``): a contrastive backbone made from a
release's own crops, and ``init=`` of stage 1 / stage 2 taking its backbone."""

import numpy as np
import pytest
from PIL import Image

torch = pytest.importorskip("torch")

from acciturn_data.baseline.losses import contrastive_loss  # noqa: E402
from acciturn_data.baseline.models import build_model  # noqa: E402
from acciturn_data.baseline.stages import ContrastItems, random_box_view  # noqa: E402
from acciturn_data.baseline.train import TrainConfig, load_checkpoint, train  # noqa: E402
from acciturn_data.errors import CheckpointError  # noqa: E402
from acciturn_data.testing import make_release  # noqa: E402
from helpers import run_cli, tiny_train  # noqa: E402


def test_the_contrastive_loss_rewards_finding_the_partner_view():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(16, 64, generator=g)
    matched = contrastive_loss(z, z + 0.01 * torch.randn(16, 64, generator=g), 0.2)
    shuffled = contrastive_loss(z, z[torch.randperm(16, generator=g)], 0.2)
    # chance among the 31 other views is log(31); a partner found is far below, a wrong one above
    assert matched.item() < 0.3 and shuffled.item() > np.log(31)


def test_views_move_and_scale_the_crop_but_never_mirror_it():
    image = Image.fromarray(np.arange(64 * 48 * 3, dtype=np.uint8).reshape(48, 64, 3) % 251)
    for seed in range(20):
        view = random_box_view(image, np.random.default_rng(seed), 0.6)
        w, h = view.size
        assert 0.6 * 64 * 48 * 0.9 <= w * h <= 64 * 48 and w <= 64 and h <= 48
        # the view is a box of the image, in the same orientation
        a = np.asarray(view).astype(int)
        full = np.asarray(image).astype(int)
        found = [(y, x) for y in range(48 - h + 1) for x in range(64 - w + 1) if np.array_equal(full[y:y + h, x:x + w], a)]
        assert found


def test_pretraining_makes_a_backbone_that_stage1_and_stage2_start_from(tmp_path):
    rel = make_release(tmp_path / "rel", videos=4, frames=6, textured=True)
    cfg = TrainConfig.checked(tiny_train(color_jitter=0.4, background="random"))
    ckpt = train("pretrain", str(rel), tmp_path / "pre", cfg)
    state = torch.load(ckpt, weights_only=True)
    assert state["stage"] == "pretrain" and (tmp_path / "pre" / "metrics.csv").is_file()
    losses = [float(line.split(",")[3]) for line in (tmp_path / "pre" / "metrics.csv").read_text().splitlines()[1:]]
    assert losses and all(np.isfinite(losses))
    pretrained = {k[len("backbone."):]: v for k, v in state["model"].items() if k.startswith("backbone.")}
    for stage in ("stage1", "stage2"):
        net = build_model(stage, cfg.backbone, str(ckpt))
        got = net.backbone.state_dict()
        assert got.keys() == pretrained.keys()
        assert all(torch.equal(got[k], pretrained[k]) for k in got)
    random_net = build_model("stage1", cfg.backbone, "random")
    assert not all(torch.equal(random_net.backbone.state_dict()[k], pretrained[k]) for k in pretrained)
    # a stage-1 run started from it trains and records the init
    s1 = train("stage1", str(rel), tmp_path / "s1", TrainConfig.checked(tiny_train(init=str(ckpt))))
    assert torch.load(s1, weights_only=True)["config"]["init"] == str(ckpt)


def test_a_pretrain_checkpoint_is_refused_where_it_cannot_serve(tmp_path):
    rel = make_release(tmp_path / "rel", videos=3, frames=5)
    cfg = TrainConfig.checked(tiny_train())
    ckpt = train("pretrain", str(rel), tmp_path / "pre", cfg)
    with pytest.raises(CheckpointError, match="pretrained for backbone 'resnet18', this run's backbone is 'resnet34'"):
        build_model("stage1", "resnet34", str(ckpt))
    with pytest.raises(CheckpointError, match="predicts no poses; use it as init="):
        load_checkpoint(ckpt)
    out = run_cli("predict", "--checkpoint", ckpt, "--release", rel, "--out", tmp_path / "p.jsonl")
    assert out.returncode != 0 and "predicts no poses" in out.stderr and "Traceback" not in out.stderr


def test_contrast_items_are_two_different_views_of_one_crop_and_repeat_by_seed(tmp_path):
    import acciturn_data

    rel = make_release(tmp_path / "rel", videos=2, frames=4, textured=True)
    ds = acciturn_data.load(split="train", source=str(rel), decode_mask=True)
    cfg = TrainConfig.checked(tiny_train(color_jitter=0.4, background="random"))
    items = ContrastItems(ds, np.arange(len(ds)), cfg, epoch=0)
    a1, b1 = items[0]
    a2, b2 = ContrastItems(ds, np.arange(len(ds)), cfg, epoch=0)[0]
    assert torch.equal(a1, a2) and torch.equal(b1, b2)
    assert a1.shape == (3, cfg.image_size, cfg.image_size) and not torch.equal(a1, b1)
    assert not torch.equal(ContrastItems(ds, np.arange(len(ds)), cfg, epoch=1)[0][0], a1)
