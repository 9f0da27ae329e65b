"""The loader's compiled schema check must agree with jsonschema."""

import copy
import json

import numpy as np
import pytest

import acciturn_data
from acciturn_data.schema import fast_checker, schema_errors

MUTATIONS = [
    ("split", "trian"), ("split", None), ("frame_index", -1), ("frame_index", 1.5), ("frame_index", "3"),
    ("key", "a.b"), ("key", ""), ("R_sfm", None), ("R_sfm", [[1, 0, 0], [0, 1, 0]]), ("R_sfm", [[1, 0, 0], [0, 1, 0], [0, 0, "x"]]),
    ("R_cali", None), ("R_cali", [[True, 0, 0], [0, 1, 0], [0, 0, 1]]), ("azimuth_deg", 181.0), ("elevation_deg", -91),
    ("cali_err_deg", -0.1), ("cali_err_deg", None), ("has_mask", 1), ("image_width", 0), ("bbox_xyxy", [1, 2, 3]),
    ("category", "Car"), ("schema_version", "2.0.0"), ("extra_field", 1), ("K", None), ("R_gt", "I"),
]


@pytest.fixture(scope="module")
def record(release):
    ds = acciturn_data.load(split=None, source=release)
    return json.loads(ds.raw(0)["json"])


def test_valid_record_passes(record):
    assert fast_checker("sample")(record) and not schema_errors("sample", record)


@pytest.mark.parametrize("field,value", MUTATIONS)
def test_mutations_agree(record, field, value):
    bad = copy.deepcopy(record)
    bad[field] = value
    assert fast_checker("sample")(bad) == (not schema_errors("sample", bad))


def test_missing_fields_agree(record):
    for field in list(record):
        bad = {k: v for k, v in record.items() if k != field}
        assert fast_checker("sample")(bad) == (not schema_errors("sample", bad)) == False  # noqa: E712


def test_random_mutations_agree(record):
    rng = np.random.default_rng(0)
    values = [None, -5, 0, 3.5, 400.0, "x", "train", True, [], [1, 2, 3, 4], [[0] * 3] * 3, {}]
    for _ in range(500):
        bad = copy.deepcopy(record)
        for _ in range(int(rng.integers(1, 3))):
            bad[list(record)[int(rng.integers(len(record)))]] = values[int(rng.integers(len(values)))]
        assert fast_checker("sample")(bad) == (not schema_errors("sample", bad))


@pytest.mark.parametrize("name", ["video", "manifest"])
def test_other_schemas_compile(name, release):
    from acciturn_data.loader import open_release

    rel = open_release(release)
    doc = rel.manifest if name == "manifest" else rel.videos.to_pylist()[0]
    assert fast_checker(name)(doc) and not schema_errors(name, doc)
