"""What HF ``datasets`` / torchvision users reach for (typed features, a collate_fn for the
default format, ``filter``, ``with_format``, ``to_pandas`` without storage columns) and the
dataset's read options stated once, streaming as a chain of generators."""

from __future__ import annotations

import dataclasses
import inspect
import math

import numpy as np
import pyarrow.compute as pc
import pytest
from PIL import Image

import acciturn_data
from acciturn_data.dataset import ReadOptions, shuffle_buffer
from acciturn_data.errors import ConfigError, EmptySelectionWarning, SelectionError
from acciturn_data.format import INDEX_STORAGE_COLUMNS
from acciturn_data.sample_fields import Feature
from acciturn_data.testing import make_release


@pytest.fixture(scope="module")
def uncalibrated(tmp_path_factory):
    return make_release(tmp_path_factory.mktemp("unc") / "release", videos=3, frames=5, seed=2, calibrated=False)


# -- read options, stated once ---------------------------------------------------------------
def test_load_takes_its_read_options_from_read_options(release):
    params = inspect.signature(acciturn_data.load).parameters
    for f in dataclasses.fields(ReadOptions):
        assert params[f.name].kind is inspect.Parameter.KEYWORD_ONLY and params[f.name].default == f.default, f.name
    ds = acciturn_data.load(release, options=ReadOptions(shuffle=True, seed=4), seed=9, image_size=32)
    assert ds.options == ReadOptions(shuffle=True, seed=9, image_size=32)
    assert ds.shuffle is True and ds.seed == 9  # the options read as attributes
    assert ds[1:3].options == ds.options and ds.subset([0]).options == ds.options and ds.stream().options == ds.options
    with pytest.raises(TypeError, match=r"load\(\) got an unexpected keyword argument 'shufle' \(read options are shuffle, "):
        acciturn_data.load(release, shufle=True)
    with pytest.raises(ConfigError, match="partition must be 'sample' or 'video', not 'clip'"):
        acciturn_data.load(release, partition="clip")
    with pytest.raises(ConfigError, match="image_size must be a positive integer"):
        ReadOptions(image_size=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ds.options.seed = 1


def test_the_shuffle_buffer_stage_mixes_within_its_size():
    size = 8
    out = list(shuffle_buffer(iter(range(200)), size, np.random.default_rng(0)))
    assert sorted(out) == list(range(200)) and out != list(range(200))
    # a sample leaves at most size - 1 places before it arrived: the buffer holds no more
    assert all(v <= k + size - 1 for k, v in enumerate(out))
    assert out == list(shuffle_buffer(iter(range(200)), size, np.random.default_rng(0)))  # deterministic


def test_streaming_chain_gives_each_sample_once_and_the_seeded_order(release):
    ds = acciturn_data.load(release, split=None, shuffle=True, seed=1, shuffle_buffer=5)
    first = [s["key"] for s in ds]
    assert sorted(first) == sorted(ds.keys) and first != ds.keys
    assert [s["key"] for s in ds] == first  # same epoch, same order
    ds.set_epoch(1)
    assert [s["key"] for s in ds] != first


# -- typed features --------------------------------------------------------------------------
def _conforms(value, feature: Feature) -> bool:
    if value is None:
        return feature.nullable
    if feature.kind == "image":
        return isinstance(value, Image.Image) and len(np.asarray(value).shape) == len(feature.shape)
    if feature.kind == "array":
        return isinstance(value, np.ndarray) and value.shape == feature.shape and value.dtype == np.dtype(feature.dtype)
    if feature.kind == "list":
        return isinstance(value, list) and len(value) == feature.shape[0]
    if feature.kind == "tensor":
        return tuple(value.shape) == feature.shape and str(value.dtype) == f"torch.{feature.dtype}"
    kinds = {"string": str, "int64": int, "float64": float}
    return isinstance(value, kinds[feature.dtype])


def test_features_are_typed_and_describe_every_field(release, uncalibrated):
    for root in (release, uncalibrated):
        ds = acciturn_data.load(root, split=None, decode_mask=True)
        assert all(isinstance(f, Feature) for f in ds.features.values())
        assert list(ds.features) == list(ds[0])
        for name, value in ds[0].items():
            assert _conforms(value, ds.features[name]), (root.name, name, value, ds.features[name])
    ds = acciturn_data.load(release)
    R = ds.features["R_sfm"]
    assert (R.kind, R.dtype, R.shape, R.nullable, R.unit) == ("array", "float64", (3, 3), False, "rotation")
    assert ds.features["R_cali"].nullable and ds.features["cali_err_deg"].unit == "deg"
    assert "camera-from-object" in R and str(R).startswith("array float64 (3, 3): ")


def test_torch_features_match_torch_samples(release):
    pytest.importorskip("torch")
    ds = acciturn_data.load(release, format="torch", image_size=40, decode_mask=True)
    assert ds.features["image"].shape == (3, 40, 40) and ds.features["image"].dtype == "float32"
    sample = ds[0]
    for name, value in sample.items():
        assert _conforms(value, ds.features[name]), (name, ds.features[name])


# -- collate_fn, with_format -----------------------------------------------------------------
def test_collate_fn_batches_the_default_pil_format(release, uncalibrated):
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    from acciturn_data.torch import collate

    ds = acciturn_data.load(release, image_size=48)
    batch = next(iter(DataLoader(ds, batch_size=4, collate_fn=ds.collate_fn)))
    assert isinstance(ds[0]["image"], Image.Image)
    assert batch["image"].shape == (4, 3, 48, 48) and batch["image"].dtype == torch.float32
    assert batch["R_sfm"].shape == (4, 3, 3) and batch["key"] == ds.keys[:4]
    assert torch.allclose(batch["R_sfm"][1], torch.as_tensor(ds[1]["R_sfm"]))
    unc = acciturn_data.load(uncalibrated, split=None)
    loose = next(iter(DataLoader(unc.stream(), batch_size=3, collate_fn=collate)))  # absent values: NaN
    assert loose["image"].shape == (3, 3, 224, 224) and torch.isnan(loose["R_cali"]).all()
    assert all(math.isnan(v) for v in loose["cali_err_deg"].tolist())
    masked = acciturn_data.load(release, decode_mask=True)
    assert collate([masked[0], masked[1]], image_size=16)["mask"].shape == (2, 16, 16)


def test_with_format_switches_the_sample_format_and_shares_the_epoch(release):
    torch = pytest.importorskip("torch")
    ds = acciturn_data.load(release, shuffle=True)
    tensors = ds.with_format("torch", image_size=32)
    assert tensors.options == dataclasses.replace(ds.options, format="torch", image_size=32)
    assert isinstance(tensors[0]["image"], torch.Tensor) and tensors[0]["image"].shape == (3, 32, 32)
    assert isinstance(ds[0]["image"], Image.Image)  # the original keeps its format
    assert tensors.with_format(None).options == dataclasses.replace(ds.options, image_size=32)
    ds.set_epoch(3)
    assert tensors.epoch == 3 and [s["key"] for s in tensors] == [s["key"] for s in ds]
    with pytest.raises(ConfigError, match="format must be None or 'torch', not 'numpy'"):
        ds.with_format("numpy")


# -- filter, to_pandas -----------------------------------------------------------------------
def test_filter_on_index_columns(release):
    ds = acciturn_data.load(release, split=None, decode_mask=True)
    clip = ds.video_ids[0]
    by_keyword = ds.filter(video_id=clip)
    assert by_keyword.keys == acciturn_data.load(release, split=None, video_ids=[clip]).keys
    assert by_keyword.options == ds.options and by_keyword[0]["video_id"] == clip
    low = ds.filter(lambda row: row["cali_err_deg"] <= 15)
    assert low.keys == acciturn_data.load(release, split=None, max_cali_err=15).keys and 0 < len(low) < len(ds)
    assert ds.filter(pc.field("cali_err_deg") <= 15).keys == low.keys
    batched = ds.filter(lambda cols: [e <= 15 for e in cols["cali_err_deg"]], batched=True)
    assert batched.keys == low.keys
    both = ds.filter(lambda row: row["frame_index"] % 2 == 0, split=["train", "val"])
    assert both.keys == [k for k, r in zip(ds.keys, ds.rows.to_pylist()) if r["frame_index"] % 2 == 0
                         and r["split"] in ("train", "val")]
    with pytest.raises(SelectionError, match=r"filter\(\): no index column 'clip'; the columns are key, video_id"):
        ds.filter(clip="x")
    with pytest.raises(SelectionError, match=r"frame_index='first' is not a value of column frame_index \(int64\)"):
        ds.filter(frame_index="first")
    with pytest.raises(SelectionError, match="the expression cannot be evaluated"):
        ds.filter(pc.field("no_such_column") > 1)
    with pytest.warns(EmptySelectionWarning, match=rf"filter\(\) keeps none of the {len(ds)} samples"):
        assert len(ds.filter(category="truck")) == 0


def test_to_pandas_leaves_out_the_storage_columns(release):
    ds = acciturn_data.load(release, split="train")
    frame = ds.to_pandas()
    assert not set(INDEX_STORAGE_COLUMNS) & set(frame.columns)
    assert {"key", "video_id", "frame_index", "split", "category", "R_sfm", "cali_err_deg"} <= set(frame.columns)
    assert list(frame["key"]) == ds.keys
    full = ds.to_pandas(storage_columns=True)
    assert list(full.columns) == ds.rows.column_names and {"sample_offset", "sample_xxh3_128"} <= set(full.columns)
