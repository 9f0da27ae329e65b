"""Training runs are bound to what they trained (release, stage, effective config), resuming is
explicit, epochs have the configured number of steps, a finished run keeps only its final
weights, and every user mistake on the torch commands is one line."""

import hashlib
import json
import pickle
from argparse import Namespace

import pytest

torch = pytest.importorskip("torch")

from acciturn_data.baseline.train import TrainConfig, train  # noqa: E402
from acciturn_data.cli import main  # noqa: E402
from acciturn_data.errors import RunMismatchError  # noqa: E402
from acciturn_data.testing import make_release  # noqa: E402
from acciturn_data.outputs import OutputError  # noqa: E402
from helpers import tiny_train  # noqa: E402

TINY = tiny_train(steps_per_epoch=1)


@pytest.fixture(scope="module")
def run(release, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "s1"
    train("stage1", str(release), out, TrainConfig(**TINY))
    return out


def test_an_existing_run_is_continued_only_when_asked(release, run):
    with pytest.raises(OutputError, match=r"already holds a training run \(stage1 on acciturn-fixture 0.0.1\).*--resume"):
        train("stage1", str(release), run, TrainConfig(**TINY))
    before = (run / "model.pt").stat().st_mtime_ns
    assert train("stage1", str(release), run, TrainConfig(**TINY), resume=True) == run / "model.pt"
    assert (run / "model.pt").stat().st_mtime_ns == before  # complete: nothing trained again
    # settings that do not change what is trained may differ
    assert train("stage1", str(release), run, TrainConfig(**dict(TINY, num_workers=2)), resume=True) == run / "model.pt"


def test_resuming_with_another_release_stage_or_config_names_the_difference(release, run, tmp_path):
    other = make_release(tmp_path / "other", videos=4, frames=6, seed=11, version="0.0.2")
    with pytest.raises(RunMismatchError, match=r"release: acciturn-fixture 0\.0\.1 .* -> acciturn-fixture 0\.0\.2"):
        train("stage1", str(other), run, TrainConfig(**TINY), resume=True)
    with pytest.raises(RunMismatchError, match="stage: stage1 -> stage2"):
        train("stage2", str(release), run, TrainConfig(**dict(TINY, max_cali_err=30.0)), resume=True)
    with pytest.raises(RunMismatchError, match=r"lr: 0\.001 -> 0\.002; .*epochs|lr: 0\.001 -> 0\.002"):
        train("stage1", str(release), run, TrainConfig(**dict(TINY, lr=2e-3)), resume=True)
    with pytest.raises(RunMismatchError, match=r"backbone: 'resnet18' -> 'resnet34'"):
        train("stage1", str(release), run, TrainConfig(**dict(TINY, backbone="resnet34")), resume=True)


def test_cli_run_records_effective_config_honours_steps_and_keeps_only_final_weights(cli, release, tmp_path):
    cfg = tmp_path / "cfg.json"
    # about 6 pairs per epoch (1 per training clip): fewer than steps_per_epoch x batch_size
    cfg.write_text(json.dumps(dict(TINY, epochs=2, steps_per_epoch=1, batch_size=8, pairs={"pairs_per_video": 1})))
    out = tmp_path / "run"
    rc, stdout, err = cli("train", "stage1", "--release", release, "--out", out, "--config", cfg,
                           "--set", "steps_per_epoch=3", "lr=0.002")
    assert rc == 0, err
    recorded = json.loads((out / "config.json").read_text())
    assert recorded["steps_per_epoch"] == 3 and recorded["lr"] == 0.002 and recorded["stage"] == "stage1"
    manifest = (release / "manifest.json").read_bytes()
    assert recorded["release_manifest_sha256"] == hashlib.sha256(manifest).hexdigest()
    assert recorded["release_version"] == "0.0.1"
    rows = [r.split(",") for r in (out / "metrics.csv").read_text().splitlines()[1:]]
    assert [int(r[0]) for r in rows] == [0, 0, 0, 1, 1, 1]  # 3 steps per epoch, as configured
    assert sorted(p.name for p in out.iterdir() if p.suffix == ".pt") == ["model.pt"]
    state = torch.load(out / "model.pt", map_location="cpu", weights_only=True)
    assert "optimizer" not in state and state["release_manifest_sha256"] == recorded["release_manifest_sha256"]
    rc, _, err = cli("train", "stage1", "--release", release, "--out", out, "--config", cfg, "--resume")
    assert rc == 2 and len(err.splitlines()) == 1 and "steps_per_epoch: 3 -> 1" in err and "lr: 0.002 -> 0.001" in err, err


def test_config_mistakes_are_one_line(cli, release, tmp_path):
    out = tmp_path / "run"
    for args, want in (
        (["--set", "epochs=abc"], "epochs: expected an integer, got 'abc'"),
        (["--set", "epochs", "3"], "--set epochs: expected KEY=VALUE"),
        (["--config", "paper_stage3"], "unknown config 'paper_stage3': not a file, and the shipped configs are "
                                       "cpu_smoke_stage1, cpu_smoke_stage2, paper_stage1, paper_stage2"),
        (["--set", "nope=1"], "nope: unknown key"),
    ):
        rc, _, err = cli("train", "stage1", "--release", release, "--out", out, *args)
        assert rc == 2 and len(err.splitlines()) == 1 and want in err and "Traceback" not in err, (args, err)
    assert not out.exists()


def test_stage2_on_an_uncalibrated_release_gives_command_line_advice(cli, tmp_path):
    raw = make_release(tmp_path / "raw", videos=3, frames=4, calibrated=False)
    rc, _, err = cli("train", "stage2", "--release", raw, "--out", tmp_path / "run")
    assert rc == 2 and len(err.splitlines()) == 1 and "--set max_cali_err=null" in err and "max_cali_err=None" not in err, err
    assert not (tmp_path / "run").exists()
    from acciturn_data.errors import NotCalibratedError

    with pytest.raises(NotCalibratedError):  # --debug: the exception (and its traceback) is not caught
        main(["--debug", "train", "stage2", "--release", str(raw), "--out", str(tmp_path / "run")])


def test_non_checkpoint_files_are_one_line(cli, release, run, tmp_path):
    pickled = tmp_path / "model.pkl"
    pickled.write_bytes(pickle.dumps(Namespace(model={}, stage="stage1")))
    (tmp_path / "images").mkdir()
    for bad in (pickled, tmp_path / "missing.pt", run, release / "manifest.json"):
        rc, _, err = cli("predict", "--checkpoint", bad, "--images", tmp_path / "images", "--out", tmp_path / "p.jsonl")
        assert rc == 2 and len(err.splitlines()) == 1 and str(bad) in err and "Traceback" not in err, err
        rc, _, err = cli("calibrate", "--release", release, "--checkpoint", bad, "--out", tmp_path / "cal")
        assert rc == 2 and len(err.splitlines()) == 1 and str(bad) in err, err
    rc, _, err = cli("predict", "--checkpoint", run, "--images", tmp_path / "images", "--out", tmp_path / "p.jsonl")
    assert f"the run's checkpoint is {run / 'model.pt'}" in err


def test_config_pairs_are_pair_options_recorded_as_before(cli, release, tmp_path):
    from dataclasses import asdict

    from acciturn_data.baseline.train import run_differences, run_record
    from acciturn_data.pairs import PairOptions

    cfg = TrainConfig.checked({"pairs": {"pairs_per_video": 3}})
    assert cfg.pairs == PairOptions(pairs_per_video=3) == TrainConfig(pairs={"pairs_per_video": 3}).pairs
    full = {"min_gap": 1, "max_gap": None, "min_angle_deg": 0.0, "max_angle_deg": 180.0, "pairs_per_video": 3}
    assert asdict(cfg)["pairs"] == full  # config.json keeps the JSON object of the runs written before
    now = run_record("stage1", str(release), cfg)
    assert now["pairs"] == full
    assert run_differences(dict(now, pairs={"pairs_per_video": 3}), now) == []  # a run recorded with some keys only
    assert run_differences(dict(now, pairs=dict(full, min_gap=2)), now) == [f"pairs: {dict(full, min_gap=2)!r} -> {full!r}"]
    rc, _, err = cli("train", "stage1", "--release", release, "--out", tmp_path / "run", "--set", 'pairs={"gap": 1}')
    assert rc == 2 and len(err.splitlines()) == 1 and "pairs" in err and "gap" in err and "unknown key" in err, err


class _Marks:
    """A pickle that, if it were ever unpickled, would create the file ``path``."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        import pathlib

        return pathlib.Path.touch, (pathlib.Path(self.path),)


@pytest.mark.parametrize("kind", ["pickle", "missing", "not torch", "other weights"])
def test_a_bad_init_file_is_one_line_and_leaves_no_run_folder(cli, release, tmp_path, kind):
    bad, marker = tmp_path / "evil.pt", tmp_path / "unpickled"
    if kind == "pickle":
        bad.write_bytes(pickle.dumps({"model": _Marks(marker)}))
    elif kind == "not torch":
        bad.write_text("not weights")
    elif kind == "other weights":
        torch.save({"model": {"w": torch.zeros(2)}}, bad)
    out = tmp_path / "run"
    rc, _, err = cli("train", "stage1", "--release", release, "--out", out, "--set", f"init={bad}",
                     *[f"{k}={v}" for k, v in TINY.items() if k != "init"])
    assert rc == 2 and len(err.splitlines()) == 1 and str(bad) in err and "Traceback" not in err, err
    assert not out.exists() and not marker.exists()
