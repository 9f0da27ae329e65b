"""docs/schema.md and the schema files must agree field by field."""

import json
import re
from pathlib import Path

import pyarrow as pa
import pytest

from acciturn_data.schema import load_schema, schema_path
from acciturn_data.format import INDEX_SCHEMA, MATRIX, VIDEO_SCHEMA

ROOT = Path(__file__).resolve().parents[1]


def doc_tables():
    text = (ROOT / "docs" / "schema.md").read_text()
    tables, current = {}, None
    for line in text.splitlines():
        heading = re.match(r"^### (\S+)", line)
        if heading:
            current = heading.group(1)
            tables[current] = []
        elif current and line.startswith("| `"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            tables[current].append((cells[0].strip("`"), cells[1], cells[2], cells[3]))
    return tables


def describe(prop):
    if "$ref" in prop:
        return "matrix3x3", False
    if "anyOf" in prop:
        inner = [p for p in prop["anyOf"] if p.get("type") != "null"][0]
        return describe(inner)[0], True
    t = prop["type"]
    if isinstance(t, list):
        return [x for x in t if x != "null"][0], "null" in t
    return t, False


@pytest.mark.parametrize("name", ["sample", "video", "manifest"])
def test_doc_table_matches_schema(name):
    schema = load_schema(name)
    assert schema_path(name).name == f"{name}.v1.schema.json"
    rows = doc_tables()[name]
    assert [r[0] for r in rows] == list(schema["properties"]), "fields differ or are out of order"
    for field, typ, unit, nullable in rows:
        t, n = describe(schema["properties"][field])
        assert typ == t, f"{name}.{field}: doc says {typ}, schema says {t}"
        assert (nullable == "yes") == n, f"{name}.{field}: nullability differs"
        assert unit == schema["properties"][field].get("x-unit", "-"), f"{name}.{field}: unit differs"
    # every field is required except those added in a later minor version (old releases lack them)
    assert set(schema["required"]) == {k for k, v in schema["properties"].items() if "x-since" not in v}


def _arrow_name(t):
    if t == MATRIX:
        return "matrix3x3"
    return {pa.string(): "string", pa.int64(): "int64", pa.float64(): "float64", pa.bool_(): "bool"}[t]


def test_index_doc_matches_writer():
    rows = doc_tables()["index.parquet"]
    assert [(r[0], r[1]) for r in rows] == [(f.name, _arrow_name(f.type)) for f in INDEX_SCHEMA]


def test_videos_parquet_columns_are_the_video_record():
    assert [f.name for f in VIDEO_SCHEMA] == list(load_schema("video")["properties"])


def test_schema_files_are_valid_2020_12():
    import jsonschema

    for path in (ROOT / "schemas").glob("*.schema.json"):
        schema = json.loads(path.read_text())
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        jsonschema.Draft202012Validator.check_schema(schema)
