"""The versioned JSON Schemas (``schemas/*.v1.schema.json``) and validation against them.

The schema files are the contract; this module only loads them. Records are validated with
JSON Schema 2020-12. Errors name the file (or shard member) and every violated field.
"""

from __future__ import annotations

import functools
import re
import json
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import jsonschema

from .errors import AcciturnError

SCHEMA_VERSION = "1.4.0"
SCHEMA_MAJOR = int(SCHEMA_VERSION.split(".")[0])
SCHEMA_NAMES = ("sample", "video", "manifest", "prediction")
SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"


class SchemaError(AcciturnError, ValueError):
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


def parse_record(data: "bytes | bytearray | memoryview | str", where: str) -> Any:
    """The JSON value in ``data`` (a shard member's bytes); :class:`SchemaError` naming ``where``
    when it is not JSON, or JSON no reader should accept: nested past the interpreter's
    recursion limit, or an integer longer than Python's digit limit. ``NaN`` and ``Infinity``
    parse as floats (see ``cali_err_deg`` in docs/schema.md)."""
    try:
        return json.loads(bytes(data) if isinstance(data, memoryview) else data)
    except RecursionError:
        raise SchemaError(f"{where} is not usable JSON (nested too deeply)") from None
    except UnicodeDecodeError as exc:
        raise SchemaError(f"{where} is not JSON (not UTF-8: {exc})") from None
    except ValueError as exc:  # JSONDecodeError, and an integer over the digit limit
        raise SchemaError(f"{where} is not JSON ({exc})") from None


def record_errors(name: str, record: Any, *, fast: bool = False) -> List[str]:
    """:func:`schema_errors` (or :func:`fast_schema_errors` with ``fast``), with a record too
    deeply nested to check reported as a violation instead of a ``RecursionError``."""
    try:
        return fast_schema_errors(name, record) if fast else schema_errors(name, record)
    except RecursionError:
        return ["<record>: nested too deeply"]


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


# -- fast checking ------------------------------------------------------------------------
# The loader checks every record it reads. Full jsonschema validation costs ~0.5 ms per
# record (twice a JPEG decode), so the schema is compiled into nested closures for the
# keywords our schemas use; a record that fails is re-validated with jsonschema for the
# error messages. Schemas using any other keyword are refused by the compiler.

_Check = Callable[[Any], bool]
_SUPPORTED = {"$schema", "$id", "$defs", "title", "description", "x-unit", "x-schema-version", "x-since", "type",
              "properties", "required", "additionalProperties", "items", "minItems", "maxItems", "enum",
              "const", "pattern", "minimum", "maximum", "maxLength", "anyOf", "$ref"}
_TYPES: Dict[str, Callable[[Any], bool]] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: (isinstance(v, int) and not isinstance(v, bool)) or (isinstance(v, float) and v.is_integer()),
    "number": lambda v: type(v) is float or type(v) is int,
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}


_ANNOTATIONS = {"description", "title", "x-unit", "$schema", "$id", "$defs", "x-schema-version", "x-since"}


def _number_array(node: Dict[str, Any], root: Dict[str, Any]) -> Optional[_Check]:
    """One closure for ``{"type": "array", "minItems", "maxItems", "items": <number or such array>}``
    (vectors and matrices, the bulk of a record), or None when ``node`` is not of that form."""
    if set(node) - _ANNOTATIONS - {"type", "minItems", "maxItems", "items"} or node.get("type") != "array":
        return None
    lo, hi = node.get("minItems", 0), node.get("maxItems", float("inf"))
    items = node.get("items")
    if isinstance(items, dict) and "$ref" in items and len(items) == 1:
        items = _resolve(items["$ref"], root)
    if items == {"type": "number"}:
        return lambda v: type(v) is list and lo <= len(v) <= hi and all(type(x) is float or type(x) is int for x in v)
    inner = _number_array(items, root) if isinstance(items, dict) else None
    if inner is None:
        return None
    return lambda v: type(v) is list and lo <= len(v) <= hi and all(inner(x) for x in v)


def _resolve(ref: str, root: Dict[str, Any]) -> Dict[str, Any]:
    if not ref.startswith("#/"):
        raise NotImplementedError(f"only local $ref is supported, not {ref}")
    target: Any = root
    for part in ref[2:].split("/"):
        target = target[part]
    return target


def _compile(node: Dict[str, Any], root: Dict[str, Any]) -> _Check:
    unknown = set(node) - _SUPPORTED
    if unknown:
        raise NotImplementedError(f"fast checker does not support schema keywords {sorted(unknown)}")
    fast = _number_array(node, root)
    if fast is not None:
        return fast
    checks: List[_Check] = []
    if "$ref" in node:
        checks.append(_compile(_resolve(node["$ref"], root), root))
    if "type" in node:
        kinds = [node["type"]] if isinstance(node["type"], str) else list(node["type"])
        tests = [_TYPES[k] for k in kinds]
        checks.append(tests[0] if len(tests) == 1 else (lambda v: any(t(v) for t in tests)))
    if "anyOf" in node:
        options = [_compile(n, root) for n in node["anyOf"]]
        checks.append(lambda v: any(o(v) for o in options))
    if "enum" in node:
        allowed = node["enum"]
        checks.append(lambda v: any(v == a and type(v) is type(a) for a in allowed))
    if "const" in node:
        const = node["const"]
        checks.append(lambda v: v == const and type(v) is type(const))
    if "pattern" in node:
        rx = re.compile(node["pattern"])
        checks.append(lambda v: not isinstance(v, str) or rx.search(v) is not None)
    if "maxLength" in node:
        n = node["maxLength"]
        checks.append(lambda v: not isinstance(v, str) or len(v) <= n)
    number = _TYPES["number"]
    if "minimum" in node:  # as jsonschema: only a number below the bound fails (NaN does not)
        lo = node["minimum"]
        checks.append(lambda v: not number(v) or not v < lo)
    if "maximum" in node:
        hi = node["maximum"]
        checks.append(lambda v: not number(v) or not v > hi)
    if "minItems" in node or "maxItems" in node:
        lo, hi = node.get("minItems", 0), node.get("maxItems", float("inf"))
        checks.append(lambda v: not isinstance(v, list) or lo <= len(v) <= hi)
    if "items" in node:
        if node["items"] == {"type": "number"}:  # hot path: matrix rows
            checks.append(lambda v: not isinstance(v, list) or all(type(x) is float or type(x) is int for x in v))
        else:
            item = _compile(node["items"], root)
            checks.append(lambda v: not isinstance(v, list) or all(item(x) for x in v))
    if "required" in node:
        req = list(node["required"])
        checks.append(lambda v: not isinstance(v, dict) or all(k in v for k in req))
    if "properties" in node:
        props = {k: _compile(s, root) for k, s in node["properties"].items()}
        extra = node.get("additionalProperties", True)
        if isinstance(extra, dict):
            raise NotImplementedError("additionalProperties with a schema is not supported")

        def check_props(v: Any) -> bool:
            if not isinstance(v, dict):
                return True
            for k, x in v.items():
                c = props.get(k)
                if c is None:
                    if extra is False:
                        return False
                elif not c(x):
                    return False
            return True

        checks.append(check_props)
    if len(checks) == 1:
        return checks[0]
    if len(checks) == 2:
        first, second = checks
        return lambda v: first(v) and second(v)
    return lambda v: all(c(v) for c in checks)


@functools.lru_cache(maxsize=None)
def fast_checker(name: str) -> _Check:
    """A compiled ``record -> bool`` equivalent to validating against schema ``name``."""
    schema = load_schema(name)
    return _compile(schema, schema)


def fast_schema_errors(name: str, record: Any) -> List[str]:
    """Like :func:`schema_errors`, but fast when the record is valid (the usual case)."""
    return [] if fast_checker(name)(record) else schema_errors(name, record) or ["<record>: rejected"]
