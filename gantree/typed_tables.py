"""TOML tables read into typed dataclasses, with one-line errors: the type checker behind ``gantree
experiment``'s config files (:mod:`gantree.experiment_config`). Supports bool, int, float, str,
Literal, lists, optional values (``X | None``), nested dataclasses (sections) and lists of them.
"""

from __future__ import annotations

import difflib
import types
from dataclasses import MISSING, fields, is_dataclass
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from .errors import UsageError

__all__ = ["describe_type", "matches_type", "parse_table", "unknown_key"]


def describe_type(hint: Any) -> str:
    """What a type hint accepts, in words: ``a list of integers``, ``one of 'cpu', 'paper'``."""
    origin = get_origin(hint)
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(v) for v in get_args(hint))
    if origin is list:
        inner = describe_type(get_args(hint)[0])
        for article in ("an ", "a "):
            if inner.startswith(article):
                return f"a list of {inner[len(article):]}s"
        return f"a list, each {inner}"
    if origin in (Union, types.UnionType):
        return " or ".join(describe_type(a) for a in get_args(hint) if a is not type(None))
    if is_dataclass(hint):
        return "a table"
    return str(hint)


def matches_type(value: Any, hint: Any) -> bool:
    origin = get_origin(hint)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is Literal:
        return isinstance(value, str) and value in get_args(hint)
    if origin is list:
        return isinstance(value, list) and all(matches_type(v, get_args(hint)[0]) for v in value)
    if origin in (Union, types.UnionType):
        return any(matches_type(value, a) for a in get_args(hint) if a is not type(None))
    raise TypeError(f"unsupported config type {hint}")  # pragma: no cover - a field of a new type


def unknown_key(key: str, known: list[str], what: str) -> str:
    close = difflib.get_close_matches(key, known, n=1)
    return f"unknown {what} {key!r}" + (f" (did you mean {close[0]!r}?)" if close else f"; known: {', '.join(known)}")


def parse_table(cls: type, table: dict[str, Any], where: str) -> Any:
    """A dataclass ``cls`` from a TOML table: every key known, every value of its field's type, the
    missing ones defaulted; a field whose type is a dataclass is a section (``[name]``), a list of
    dataclasses a list of tables. ``where`` (``[agents] ``; empty at the top) prefixes every error."""
    hints = get_type_hints(cls)
    known = [f.name for f in fields(cls)]
    for key in table:
        if key not in known:
            what = "section" if not where and isinstance(table[key], dict) else "key"
            raise UsageError(f"{where}{unknown_key(key, known, what)}")
    values: dict[str, Any] = {}
    for f in fields(cls):
        hint = hints[f.name]
        if f.name not in table:
            if f.default is MISSING and f.default_factory is MISSING:
                raise UsageError(f"{where}missing key {f.name!r}")
            continue
        value = table[f.name]
        if is_dataclass(hint):  # a section
            if not isinstance(value, dict):
                raise UsageError(f"{f.name} must be a table ([{f.name}]), got {value!r}")
            values[f.name] = parse_table(hint, value, f"[{f.name}] ")
        elif get_origin(hint) is list and is_dataclass(get_args(hint)[0]):  # a list of tables
            if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
                example = getattr(get_args(hint)[0], "TOML_EXAMPLE", "{ key = value }")
                raise UsageError(f"{where}{f.name} must be a list of tables like {example}")
            values[f.name] = [parse_table(get_args(hint)[0], v, f"{where}{f.name}[{k}] ") for k, v in enumerate(value)]
        elif not matches_type(value, hint):
            if get_origin(hint) is list and isinstance(value, list):  # name the element that is wrong
                item = next(v for v in value if not matches_type(v, get_args(hint)[0]))
                raise UsageError(f"{where}{f.name}: {item!r} is not {describe_type(get_args(hint)[0])}")
            raise UsageError(f"{where}{f.name} must be {describe_type(hint)}, got {value!r}")
        else:
            values[f.name] = value
    return cls(**values)
