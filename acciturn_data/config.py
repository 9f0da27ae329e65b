"""One typed loader for every settings dataclass: :func:`from_dict`.

``from_dict(cls, data, where)`` builds the dataclass ``cls`` from a JSON-like mapping and checks
it against the dataclass's own field annotations: unknown keys (with a did-you-mean for a
near miss), values of the wrong type, nested dataclasses (checked the same way, their keys
named with dots: ``sfm.overlap``), ``Optional[X]`` (``None`` allowed), ``List[X]`` /
``Tuple[X, ...]`` / ``Sequence[X]`` / ``Dict[str, X]`` of simple types and ``Literal[...]``. Missing keys keep the
field's default; a field without a default must be given. Every problem raises one
:class:`~acciturn_data.errors.ConfigError` naming ``where`` (the file, or what the mapping is)
and the dotted key. Conventions: an ``int`` is accepted where a ``float`` is expected, a
``bool`` is never a number, a JSON list is accepted for a tuple. An instance of ``cls`` is
returned as it is.

This module imports only the errors, so every layer can use it.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import difflib
import sys
import typing
from typing import Any, Dict, Mapping, Type, TypeVar, Union

from .errors import ConfigError

__all__ = ["from_dict", "check_value", "describe_type"]

T = TypeVar("T")

_NoneType = type(None)
_LISTS = (list, tuple, set, frozenset, collections.abc.Sequence)


def _hints(cls: type) -> Dict[str, Any]:
    """The resolved field annotations of dataclass ``cls`` (strings under ``from __future__
    import annotations`` are evaluated in the class's module)."""
    module = sys.modules.get(cls.__module__)
    return typing.get_type_hints(cls, globalns=vars(module) if module else None)


def describe_type(tp: Any) -> str:
    """A type annotation in words, for messages (``an integer``, ``a number or null``, ...)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return "any value"
    if tp is _NoneType:
        return "null"
    if origin is Union:
        return " or ".join(describe_type(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in _LISTS:
        inner = args[0] if args else Any
        return f"a list of {_plural(inner)}"
    if origin is dict:
        return f"an object of {_plural(args[1]) if len(args) == 2 else 'values'}"
    if dataclasses.is_dataclass(tp):
        return f"an object ({tp.__name__})"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string",
            dict: "an object", list: "a list"}.get(tp, getattr(tp, "__name__", str(tp)))


def _plural(tp: Any) -> str:
    word = describe_type(tp)
    for article in ("an ", "a "):
        if word.startswith(article):
            return word[len(article):] + "s"
    return word


def _suggest(key: str, known: Any) -> str:
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def check_value(tp: Any, value: Any, key: str) -> Any:
    """``value`` checked against annotation ``tp`` (``key`` the dotted name for messages):
    returned converted where the convention allows (a nested dataclass built, a list for a
    tuple); raises :class:`ConfigError` ``"KEY: expected TYPE, got VALUE"`` otherwise."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    def bad() -> ConfigError:
        shown = repr(value)
        if len(shown) > 60:
            shown = shown[:57] + "..."
        return ConfigError(f"{key}: expected {describe_type(tp)}, got {shown}")

    if tp is Any:
        return value
    if tp is _NoneType:
        if value is None:
            return None
        raise bad()
    if origin is Union:
        if value is None and _NoneType in args:
            return None
        options = [a for a in args if a is not _NoneType]
        for option in options:
            try:
                return check_value(option, value, key)
            except ConfigError:
                if len(options) == 1 and _structured(option) and _shaped_like(option, value):
                    raise  # the nested problem names its own key
        raise bad()
    if origin is typing.Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return value
        raise bad()
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, key)
    if origin in _LISTS or tp in (list, tuple):
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (list, tuple)):
            raise bad()
        if origin is tuple and len(args) >= 1 and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ConfigError(f"{key}: expected a list of {len(args)} items, got {len(value)}")
            items = [check_value(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value))]
        else:
            inner = args[0] if args else Any
            items = [check_value(inner, v, f"{key}[{i}]") for i, v in enumerate(value)]
        want = origin or tp
        return want(items) if want in (tuple, set, frozenset) else items
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise bad()
        kt, vt = args if len(args) == 2 else (Any, Any)
        return {check_value(kt, k, f"{key} key"): check_value(vt, v, f"{key}.{k}") for k, v in value.items()}
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad()
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad()
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return value
        raise bad()
    if isinstance(tp, type):
        if isinstance(value, tp):
            return value
        raise bad()
    return value  # an annotation this loader does not check (a callable, a forward name)


def _structured(tp: Any) -> bool:
    return dataclasses.is_dataclass(tp) or typing.get_origin(tp) in (*_LISTS, dict)


def _shaped_like(tp: Any, value: Any) -> bool:
    """``value`` has the outer shape of ``tp`` (an object for a dataclass or dict, a list for a
    list), so a problem inside it is reported at its own key."""
    if dataclasses.is_dataclass(tp) or typing.get_origin(tp) is dict:
        return isinstance(value, Mapping)
    return isinstance(value, (list, tuple))


def from_dict(cls: Type[T], data: Any, where: str) -> T:
    """An instance of dataclass ``cls`` from the mapping ``data``, every key and value checked
    against ``cls``'s field annotations (see the module docstring).

    ``where`` names the mapping in messages: a file (``"recipes/cars.json: config"``) or a
    dotted key. An unknown key raises :class:`ConfigError` ``"WHERE.KEY: unknown key; did you
    mean 'NEAR'? (keys: ...)"``, a wrong type ``"WHERE.KEY: expected TYPE, got VALUE"``. A field
    with ``init=False`` is not a key. The dataclass's own ``__post_init__`` checks run after
    these; a ``ValueError`` they raise becomes a :class:`ConfigError` naming ``where``.
    """
    if isinstance(data, cls):
        return data
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"from_dict: {cls!r} is not a dataclass")
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected an object of {cls.__name__} settings, got {type(data).__name__}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{where} " if where.endswith(":") else f"{where}."
    values: Dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if not isinstance(key, str) or key not in fields:
            raise ConfigError(f"{name}: unknown key{_suggest(str(key), fields)} (keys: {', '.join(fields)})")
        values[key] = check_value(hints.get(key, Any), value, name)
    missing = [n for n, f in fields.items() if n not in values and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]  # type: ignore[misc]
    if missing:
        raise ConfigError(f"{prefix}{missing[0]}: missing (expected {describe_type(hints.get(missing[0], Any))})")
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
