"""The versioned JSON Schemas (``schemas/*.v1.schema.json``) and validation against them.

The schema files are the contract; this module only loads them. Records are validated with
JSON Schema 2020-12. Errors name the file (or shard member) and every violated field.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any, Dict, List

import jsonschema

SCHEMA_VERSION = "1.0.0"
SCHEMA_MAJOR = int(SCHEMA_VERSION.split(".")[0])
SCHEMA_NAMES = ("sample", "video", "manifest", "prediction")
SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"


class SchemaError(ValueError):
    """A record does not follow its schema; the message names where it came from."""


def schema_path(name: str) -> Path:
    """Path of the schema file for ``name`` (one of :data:`SCHEMA_NAMES`) at the current major."""
    return SCHEMA_DIR / f"{name}.v{SCHEMA_MAJOR}.schema.json"


@functools.lru_cache(maxsize=None)
def load_schema(name: str) -> Dict[str, Any]:
    """The parsed JSON Schema ``name``."""
    with open(schema_path(name), encoding="utf-8") as f:
        return json.load(f)


@functools.lru_cache(maxsize=None)
def _validator(name: str) -> jsonschema.Draft202012Validator:
    schema = load_schema(name)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def schema_errors(name: str, record: Any) -> List[str]:
    """Every violation of schema ``name`` by ``record``, as ``"field: message"`` strings."""
    errors = sorted(_validator(name).iter_errors(record), key=lambda e: list(e.absolute_path))
    out = []
    for err in errors:
        where = "/".join(str(p) for p in err.absolute_path) or "<record>"
        out.append(f"{where}: {err.message}")
    return out


def validate(name: str, record: Any, where: str) -> None:
    """Raise :class:`SchemaError` naming ``where`` and all violations if ``record`` is invalid."""
    errors = schema_errors(name, record)
    if errors:
        raise SchemaError(f"{where}: record violates the {name} schema: " + "; ".join(errors))


def check_schema_version(version: str, where: str) -> None:
    """Refuse a release or record whose major schema version differs from the library's."""
    try:
        major = int(str(version).split(".")[0])
    except ValueError:
        raise SchemaError(f"{where}: unreadable schema_version {version!r}") from None
    if major != SCHEMA_MAJOR:
        raise SchemaError(
            f"{where}: schema version {version} is not supported by this library "
            f"(reads major version {SCHEMA_MAJOR}, i.e. {SCHEMA_MAJOR}.x.y); "
            f"install an acciturn-data version that reads schema {major}.x"
        )
