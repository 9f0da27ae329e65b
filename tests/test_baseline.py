"""Reference baseline (torch): bins, label transforms, models, training, resume, DDP, CLI."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from acciturn_data import so3  # noqa: E402
from acciturn_data.baseline import bins  # noqa: E402
from acciturn_data.baseline.data import augment, letterbox  # noqa: E402
from acciturn_data.baseline.losses import bin_loss, decode_angles, geodesic, rotation_from_6d  # noqa: E402
from acciturn_data.baseline.models import build_model, make_backbone  # noqa: E402
from acciturn_data.baseline.train import TrainConfig, load_checkpoint, train  # noqa: E402
from acciturn_data.errors import CheckpointError  # noqa: E402
from helpers import run_cli, tiny_train  # noqa: E402

TINY = tiny_train(epochs=2, steps_per_epoch=4, checkpoint_every=2)


def test_bins_round_trip():
    rng = np.random.default_rng(0)
    a = np.stack([rng.uniform(-180, 180, 500), rng.uniform(-90, 90, 500), rng.uniform(-180, 180, 500)], 1)
    idx, off = bins.encode(a)
    assert idx.min() == 0 and (idx.max(0) < np.array(bins.NUM_BINS)).all()
    assert ((off >= 0) & (off < 1)).all()
    np.testing.assert_allclose(bins.decode(idx, off), a, atol=1e-9)


def test_decode_picks_argmax_bin_and_offset():
    logits = [torch.zeros(1, n) for n in bins.NUM_BINS]
    offsets = [torch.full((1, n), 0.5) for n in bins.NUM_BINS]
    logits[0][0, 14] = 5
    logits[1][0, 6] = 5
    logits[2][0, 12] = 5
    out = decode_angles({"logits": logits, "offsets": offsets})
    np.testing.assert_allclose(out.numpy()[0], [-180 + 14.5 * 15, -90 + 6.5 * 15, -180 + 12.5 * 15])
    idx = torch.tensor([[14, 6, 12]])
    loss = bin_loss({"logits": [l.requires_grad_() for l in logits], "offsets": offsets}, idx, torch.full((1, 3), 0.5))
    assert loss.item() > 0


def _project(R, X):
    P = (R @ X.T).T + np.array([0, 0, 10.0])
    return 100 * P[:, :2] / P[:, 2:]


def test_augmentation_label_rules_match_projection():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(30, 3))
    a, e, t = 40.0, 20.0, 10.0
    p = _project(so3.euler_to_matrix(a, e, t, degrees=True), X)
    # flip: the image of the mirrored (symmetric) object under (-a, e, -t) is the mirrored image
    pf = _project(so3.euler_to_matrix(-a, e, -t, degrees=True), X * [-1, 1, 1])
    np.testing.assert_allclose(pf, p * [-1, 1], atol=1e-9)
    # counter-clockwise on-screen rotation by r (PIL's Image.rotate(r)) adds r to in-plane
    r = np.radians(25)
    pr = _project(so3.euler_to_matrix(a, e, t + 25, degrees=True), X)
    ccw = np.stack([p[:, 0] * np.cos(r) + p[:, 1] * np.sin(r), -p[:, 0] * np.sin(r) + p[:, 1] * np.cos(r)], 1)
    np.testing.assert_allclose(pr, ccw, atol=1e-9)


def test_augment_applies_those_rules_to_pixels():
    from PIL import Image

    img = Image.new("RGB", (41, 41))
    img.putpixel((30, 20), (255, 255, 255))  # right of centre
    seen_flip = seen_keep = False
    for seed in range(20):
        out, ang = augment(img, np.array([40.0, 20.0, 10.0]), np.random.default_rng(seed), flip=True, max_inplane_deg=30)
        flipped = ang[0] == -40.0
        r = ang[2] - (-10.0 if flipped else 10.0)
        x0 = (10 - 20) if flipped else (30 - 20)  # pixel offset from the centre before rotation
        rad = np.radians(r)
        # PIL rotates counter-clockwise on screen: (dx, dy) -> (dx cos r + dy sin r, -dx sin r + dy cos r)
        want = (20 + x0 * np.cos(rad), 20 - x0 * np.sin(rad))
        arr = np.asarray(out.convert("L"), dtype=float)
        ys, xs = np.nonzero(arr > 20)
        got = (np.average(xs, weights=arr[ys, xs]), np.average(ys, weights=arr[ys, xs]))
        assert abs(got[0] - want[0]) < 1.0 and abs(got[1] - want[1]) < 1.0
        seen_flip |= flipped
        seen_keep |= not flipped
    assert seen_flip and seen_keep


def test_letterbox_pads_to_square():
    from PIL import Image

    out = letterbox(Image.new("RGB", (100, 50), (255, 0, 0)), 64)
    arr = np.asarray(out)
    assert out.size == (64, 64) and arr[0, 32].sum() == 0 and arr[32, 32, 0] == 255


def test_rotation_from_6d_matches_numpy():
    x = torch.randn(10, 6, dtype=torch.float64)
    np.testing.assert_allclose(rotation_from_6d(x).numpy(), so3.matrix_from_6d(x.numpy()), atol=1e-12)
    R = torch.from_numpy(so3.random_rotations(10, np.random.default_rng(0)))
    assert geodesic(R, R).max() < 1e-2


def test_models_output_shapes():
    x = torch.randn(2, 3, 32, 32)
    m1, m2 = build_model("stage1", "resnet18", "random").eval(), build_model("stage2", "resnet18", "random").eval()
    assert m1(x).shape == (2, 6)
    out = m2(x)
    assert [l.shape[1] for l in out["logits"]] == [24, 12, 24] and [o.shape[1] for o in out["offsets"]] == [24, 12, 24]


@pytest.fixture
def hub(tmp_path, monkeypatch):
    """An empty torch hub cache: ``$TORCH_HOME/hub`` of a new folder (torch's hub dir restored after)."""
    before = torch.hub.get_dir()
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    torch.hub.set_dir(str(tmp_path / "torch" / "hub"))
    yield tmp_path / "torch" / "hub"
    torch.hub.set_dir(before)


R18_FILE = "resnet18-f37072fd.pth"  # the file name of torchvision's ResNet18_Weights.IMAGENET1K_V1 URL


@pytest.mark.parametrize("switch", ["ACCITURN_OFFLINE", "HF_HUB_OFFLINE"])
def test_imagenet_init_offline_is_one_line_naming_the_file_to_place(hub, monkeypatch, switch):
    from acciturn_data.baseline.models import imagenet_weights_file
    from acciturn_data.errors import OfflineError

    monkeypatch.delenv("ACCITURN_OFFLINE", raising=False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setenv(switch, "1")
    expected = hub / "checkpoints" / R18_FILE
    assert imagenet_weights_file("resnet18") == expected
    with pytest.raises(OfflineError) as err:
        make_backbone("resnet18", "imagenet")
    msg = str(err.value)
    assert "\n" not in msg and "downloads are off" in msg
    assert f"place torchvision's {R18_FILE}" in msg and f"at {expected}" in msg
    assert "https://download.pytorch.org/models/" + R18_FILE in msg
    assert not (hub / "checkpoints").exists()  # nothing was fetched
    with pytest.raises(OfflineError):
        build_model("stage1", "resnet18", "imagenet")


def test_imagenet_init_loads_the_file_in_the_hub_cache(hub, monkeypatch):
    import fractions

    import torchvision

    monkeypatch.setenv("ACCITURN_OFFLINE", "1")  # a cached file needs no network
    torch.manual_seed(123)
    placed = torchvision.models.resnet18(weights=None).state_dict()  # the architecture's own keys, fc included
    path = hub / "checkpoints" / R18_FILE
    path.parent.mkdir(parents=True)
    torch.save(placed, path)
    net = make_backbone("resnet18", "imagenet")
    got = net.state_dict()
    assert set(got) == set(placed) - {"fc.weight", "fc.bias"}
    assert all(torch.equal(got[k], placed[k]) for k in got)
    torch.manual_seed(0)
    fresh = make_backbone("resnet18", "random").state_dict()
    assert not torch.equal(fresh["conv1.weight"], got["conv1.weight"])  # the file's weights, not a new init
    model = build_model("stage1", "resnet18", "imagenet")
    assert torch.equal(model.backbone.state_dict()["layer4.1.conv2.weight"], placed["layer4.1.conv2.weight"])
    torch.save({"conv1.weight": fractions.Fraction(1, 3)}, path)  # a pickled object at that name is never loaded
    with pytest.raises(CheckpointError, match=re.escape(f"{path}: not a torchvision weights file (it holds pickled Python objects")):
        make_backbone("resnet18", "imagenet")


def test_imagenet_init_from_weights_path(tmp_path):
    weights = tmp_path / "r18.pth"
    torch.save(make_backbone("resnet18", "random").state_dict() | {"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)}, weights)
    assert make_backbone("resnet18", "imagenet", weights_path=str(weights)) is not None
    with pytest.raises(CheckpointError, match=re.escape(f"{tmp_path / 'none.pth'}: ImageNet weights file for resnet18 not found")):
        make_backbone("resnet18", "imagenet", weights_path=str(tmp_path / "none.pth"))


@pytest.fixture(scope="module")
def calibrated(release):
    return release  # the fixture release is calibrated (spread of errors 0-30°)


def test_stage1_and_stage2_train_end_to_end(calibrated, tmp_path):
    cfg1 = TrainConfig(**TINY)
    ck1 = train("stage1", str(calibrated), tmp_path / "s1", cfg1)
    model, state = load_checkpoint(ck1)
    assert state["stage"] == "stage1" and state["epoch"] == 2
    rows = (tmp_path / "s1" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 4 and all(np.isfinite(float(r.split(",")[3])) for r in rows[1:])
    cfg2 = TrainConfig(**dict(TINY, max_cali_err=20.0))
    ck2 = train("stage2", str(calibrated), tmp_path / "s2", cfg2)
    assert load_checkpoint(ck2)[1]["stage"] == "stage2"
    assert sorted(p.name for p in (tmp_path / "s2").glob("*.pt")) == ["model.pt"]  # no resume state once complete


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def test_killed_run_resumes_to_identical_weights(calibrated, tmp_path):
    cfg = dict(TINY, epochs=2, steps_per_epoch=6, checkpoint_every=2)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(cfg))
    cmd = [sys.executable, "-m", "acciturn_data.cli", "train", "stage1", "--release", str(calibrated), "--config", str(cfg_file)]
    ref = subprocess.run(cmd + ["--out", str(tmp_path / "ref")], capture_output=True, text=True)
    assert ref.returncode == 0, ref.stderr
    run = tmp_path / "killed"
    proc = subprocess.Popen(cmd + ["--out", str(run)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = run / "metrics.csv"
    deadline = time.time() + 120
    while time.time() < deadline:  # kill in epoch 1 after its mid-epoch checkpoint, before the epoch ends
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 1 + 6 + 3:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (run / "model.pt").exists(), "the run finished before it was killed"
    state = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert (state["epoch"], state["step"]) != (2, 0)
    again = subprocess.run(cmd + ["--out", str(run)], capture_output=True, text=True)
    assert again.returncode == 2 and "--resume" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    resumed = subprocess.run(cmd + ["--out", str(run), "--resume"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    a, b = _state(tmp_path / "ref" / "model.pt"), _state(run / "model.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_rank_shares_are_disjoint_and_equal(calibrated):
    import acciturn_data
    from acciturn_data.pairs import PairSampler
    from acciturn_data.partition import equal_share as rank_share

    pairs = PairSampler.from_dataset(acciturn_data.load(source=str(calibrated)), seed=0).epoch_pairs()
    shares = [rank_share(pairs, r, 3) for r in range(3)]
    assert len({len(s) for s in shares}) == 1 and sum(len(s) for s in shares) > len(pairs) - 3
    flat = np.concatenate(shares)
    np.testing.assert_array_equal(flat, pairs[: len(flat)])  # contiguous shares in epoch order: no overlap


def test_ddp_two_ranks_with_gloo(calibrated, tmp_path):
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(dict(TINY, epochs=1, steps_per_epoch=2)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          "-m", "acciturn_data.cli", "train", "stage1", "--release", str(calibrated), "--config",
                          str(cfg_file), "--out", str(tmp_path / "ddp")], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert load_checkpoint(tmp_path / "ddp" / "model.pt")[1]["epoch"] == 1


def test_predict_cli_writes_evaluator_format(calibrated, tmp_path):
    ck = train("stage2", str(calibrated), tmp_path / "s2", TrainConfig(**dict(TINY, epochs=1, steps_per_epoch=1, max_cali_err=30.0)))
    out = tmp_path / "preds.jsonl"
    res = subprocess.run([sys.executable, "-m", "acciturn_data.cli", "predict", "--checkpoint", str(ck), "--release",
                          str(calibrated), "--split", "test", "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    from acciturn_data.eval import evaluate

    rep = evaluate(out, benchmark="turntable-heldout", data=str(calibrated), bootstrap=0)
    assert rep["metrics"]["n"] > 0


@pytest.fixture(scope="module")
def checkpoints(calibrated, tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpts")
    tiny = dict(TINY, epochs=1, steps_per_epoch=1)
    return {"stage1": train("stage1", str(calibrated), root / "s1", TrainConfig(**tiny)),
            "stage2": train("stage2", str(calibrated), root / "s2", TrainConfig(**dict(tiny, max_cali_err=30.0)))}


def _cli(*args):
    res = run_cli(*args)
    return res.returncode, res.stderr.strip()


def _user_folder(path):
    path.mkdir()
    (path / "config.json").write_text('{"mine": true}')
    return path


def test_calibrate_refuses_a_stage2_checkpoint(calibrated, checkpoints, tmp_path):
    rc, err = _cli("calibrate", "--release", calibrated, "--checkpoint", checkpoints["stage2"], "--out", tmp_path / "cal")
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert f"{checkpoints['stage2']}: is a stage2 checkpoint" in err and "stage1" in err
    assert not (tmp_path / "cal").exists()


def test_calibrate_never_replaces_a_users_folder_or_its_input(calibrated, checkpoints, tmp_path):
    out = _user_folder(tmp_path / "mine")
    for extra in ([], ["--overwrite"]):
        rc, err = _cli("calibrate", "--release", calibrated, "--checkpoint", checkpoints["stage1"], "--out", out, *extra)
        assert rc == 2 and len(err.splitlines()) == 1 and str(out) in err and "not an acciturn release" in err, err
    assert (out / "config.json").read_text() == '{"mine": true}'
    rc, err = _cli("calibrate", "--release", calibrated, "--checkpoint", checkpoints["stage1"], "--out", calibrated, "--overwrite")
    assert rc == 2 and "is the input" in err and len(err.splitlines()) == 1, err
    import acciturn_data

    assert acciturn_data.open_release(calibrated).version == "0.0.1"


def test_train_never_writes_into_a_users_folder(calibrated, tmp_path):
    out = _user_folder(tmp_path / "mine")
    rc, err = _cli("train", "stage1", "--release", calibrated, "--out", out, "--config", "cpu_smoke_stage1")
    assert rc == 2 and len(err.splitlines()) == 1 and str(out) in err and "not an acciturn training run" in err, err
    assert sorted(p.name for p in out.iterdir()) == ["config.json"] and (out / "config.json").read_text() == '{"mine": true}'
    with pytest.raises(FileExistsError, match="is inside the input"):  # OutputError
        train("stage1", str(calibrated), Path(calibrated) / "run", TrainConfig(**TINY))
    assert not (Path(calibrated) / "run").exists()


def test_predict_never_replaces_a_users_file(calibrated, checkpoints, tmp_path):
    mine = tmp_path / "preds.jsonl"
    mine.write_text("my results\n")
    for extra in ([], ["--overwrite"]):
        rc, err = _cli("predict", "--checkpoint", checkpoints["stage2"], "--release", calibrated, "--out", mine, *extra)
        assert rc == 2 and len(err.splitlines()) == 1 and str(mine) in err and "not a prediction file" in err, err
    assert mine.read_text() == "my results\n"
    ours = tmp_path / "ours.jsonl"
    assert _cli("predict", "--checkpoint", checkpoints["stage2"], "--release", calibrated, "--out", ours)[0] == 0
    rc, err = _cli("predict", "--checkpoint", checkpoints["stage2"], "--release", calibrated, "--out", ours)
    assert rc == 2 and "--overwrite" in err and len(err.splitlines()) == 1
    assert _cli("predict", "--checkpoint", checkpoints["stage2"], "--release", calibrated, "--out", ours, "--overwrite")[0] == 0


def test_checkpoint_errors_name_the_file(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=f"{junk}: not a checkpoint written by acciturn train"):
        load_checkpoint(junk)
    torch.save({"model": {}, "config": {}}, tmp_path / "nostage.pt")
    with pytest.raises(ValueError, match=r"nostage.pt: not a checkpoint written by acciturn train \(no stage\)"):
        load_checkpoint(tmp_path / "nostage.pt")
    with pytest.raises(CheckpointError, match="missing.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "images").mkdir()
    rc, err = _cli("predict", "--checkpoint", junk, "--images", tmp_path / "images", "--out", tmp_path / "p.jsonl")
    assert rc == 2 and len(err.splitlines()) == 1 and str(junk) in err, err
