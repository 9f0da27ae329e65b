"""The loader as a new user drives it: the documented DataLoader lines, epochs, the source given
first, filters that match nothing, and the conveniences (repr, slicing, keys, features, pandas)."""

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import acciturn_data
from acciturn_data.errors import AcciturnError, EmptySelectionWarning, NotCalibratedError, SelectionError

ROOT = Path(__file__).resolve().parents[1]


def test_source_may_come_first(release):
    ds = acciturn_data.load(release)
    assert len(ds) == len(acciturn_data.load(split="train", source=release)) > 0
    test = acciturn_data.load(release, split="test")
    assert set(test.rows["split"].to_pylist()) == {"test"}
    assert len(acciturn_data.load(Path(release), "val")) == len(acciturn_data.load("val", source=release))
    assert len(acciturn_data.load("train", None, release)) == len(ds)  # the older positional order
    with pytest.raises(SelectionError, match=r"unknown split.*'trian'.*splits are \['train', 'val', 'test'\]"):
        acciturn_data.load("trian", source=release)
    with pytest.raises(SelectionError, match="unknown split 'trian'.*no release folder"):
        acciturn_data.load("trian")


def test_index_sampler_is_exported_and_shuffle_defaults_agree(release):
    import inspect

    from acciturn_data.loader import IndexSampler

    assert acciturn_data.IndexSampler is IndexSampler
    assert inspect.signature(IndexSampler).parameters["shuffle"].default is False
    from acciturn_data.dataset import ReadOptions

    assert inspect.signature(ReadOptions).parameters["shuffle"].default is False
    assert inspect.signature(acciturn_data.load).parameters["shuffle"].default is False
    assert list(IndexSampler(5)) == [0, 1, 2, 3, 4]
    ds = acciturn_data.load(release, split=None)
    assert ds.shuffle is False and ds.options == ReadOptions()
    assert [s["key"] for s in ds] == ds.keys  # unshuffled streaming is release order


def test_unknown_filter_values_name_what_exists(release):
    with pytest.raises(SelectionError, match=r"categories: \['truck'\] not in release .* it has car"):
        acciturn_data.load(release, categories=["truck"])
    with pytest.raises(SelectionError, match=r"video_ids: \['nope'\] not in release .* it has clip0000, clip0001"):
        acciturn_data.load(release, video_ids=["nope"])
    assert issubclass(SelectionError, ValueError) and issubclass(SelectionError, AcciturnError)


def test_filters_that_select_nothing_warn_and_say_why(release):
    with pytest.warns(EmptySelectionWarning, match=r"max_cali_err=-1 selects none .*their calibration errors range from"):
        assert len(acciturn_data.load(release, max_cali_err=-1)) == 0
    val_clip = next(r["video_id"] for r in acciturn_data.open_release(release).index.to_pylist() if r["split"] == "val")
    with pytest.warns(EmptySelectionWarning, match=rf"video_ids=\['{val_clip}'\] selects none .*with split='train'"):
        assert len(acciturn_data.load(release, video_ids=[val_clip])) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(acciturn_data.load(release, video_ids=[val_clip], split="val")) > 0  # no warning when it matches


def test_not_calibrated_error_has_command_line_advice(tmp_path):
    from acciturn_data.testing import make_release

    raw = make_release(tmp_path / "raw", videos=2, frames=4, calibrated=False)
    with pytest.raises(NotCalibratedError, match="max_cali_err=None") as info:
        acciturn_data.load(raw, max_cali_err=7)
    assert "--max-cali-err" in info.value.cli_message and "max_cali_err=null" in info.value.cli_message


def test_set_epoch_reshuffles_an_existing_stream_and_persistent_workers(release):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    ds = acciturn_data.load(release, split=None, shuffle=True, seed=3, shuffle_buffer=1, format="torch", image_size=16)
    stream = ds.stream()
    firsts = []
    for epoch in range(3):
        ds.set_epoch(epoch)
        firsts.append(next(iter(stream))["key"])
    assert len(set(firsts)) == 3, firsts
    loader = DataLoader(stream, batch_size=4, num_workers=2, persistent_workers=True)
    orders = []
    for epoch in range(3):
        ds.set_epoch(epoch)
        keys = [k for batch in loader for k in batch["key"]]
        assert sorted(keys) == sorted(ds.keys)  # each sample once per epoch over both workers
        orders.append(tuple(keys))
    assert len(set(orders)) == 3
    assert isinstance(torch.tensor(0), torch.Tensor)


def test_documented_dataloader_lines_work_with_default_collate(release):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    ds = acciturn_data.load(release, format="torch", image_size=32)
    batch = next(iter(DataLoader(ds, batch_size=5, sampler=acciturn_data.IndexSampler(len(ds), 0, 1, shuffle=True))))
    assert batch["image"].shape == (5, 3, 32, 32) and batch["image"].dtype == torch.float32
    assert 0 <= float(batch["image"].min()) and float(batch["image"].max()) <= 1
    assert batch["R_cali"].shape == (5, 3, 3) and batch["R_cali"].dtype == torch.float64
    assert batch["bbox_xyxy"].shape == (5, 4) and len(batch["key"]) == 5
    streamed = [b for b in DataLoader(ds.stream(), batch_size=4, num_workers=2)]
    assert sum(len(b["key"]) for b in streamed) == len(ds)
    first = ds[0]
    R = first["R_cali"].numpy()
    np.testing.assert_allclose(R, acciturn_data.load(release)[0]["R_cali"])
    masks = acciturn_data.load(release, format="torch", image_size=32, decode_mask=True)[0]["mask"]
    assert masks.shape == (32, 32) and masks.dtype == torch.bool and masks.any()


def test_repr_slicing_keys_features_and_pandas(release):
    ds = acciturn_data.load(release, split="train", max_cali_err=20)
    text = repr(ds)
    assert str(release) in text and "0.0.1" in text and "split='train'" in text and "'max_cali_err': 20" in text
    assert f"samples={len(ds)}" in text
    assert repr(ds.release).startswith("Release(acciturn-fixture 0.0.1, calibrated")
    part = ds[2:5]
    assert isinstance(part, acciturn_data.AcciTurnDataset) and part.keys == ds.keys[2:5]
    assert part[0]["key"] == ds[2]["key"] == ds[ds.keys[2]]["key"]
    assert ds[::-1].keys == ds.keys[::-1]
    with pytest.raises(KeyError, match="no sample 'nope'"):
        ds["nope"]
    assert {"image", "R_sfm", "R_cali", "cali_err_deg"} <= set(ds.features) and "camera-from-object" in ds.features["R_sfm"]
    assert set(ds.features) == set(ds[0])
    frame = ds.to_pandas()
    assert list(frame["key"]) == ds.keys and "cali_err_deg" in frame.columns


def test_import_stays_light_and_package_is_typed():
    code = ("import sys, acciturn_data; acciturn_data.load; "
            "print([m for m in ('torch', 'acciturn_data.remote', 'acciturn_data.writer') if m in sys.modules])")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0 and res.stdout.strip() == "[]", res.stdout + res.stderr
    assert (ROOT / "acciturn_data" / "py.typed").is_file()
    assert callable(acciturn_data.download)
