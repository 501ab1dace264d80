"""Typed input errors that name the file and the field."""
from __future__ import annotations

import dataclasses
import math
import types
import typing


class DataError(ValueError):
    """Bad input data: says which file and which field, so the user can fix it."""

    def __init__(self, path, field: str | None, message: str):
        self.path, self.field = str(path), field
        where = f"{self.path}" + (f" [{field}]" if field else "")
        super().__init__(f"{where}: {message}")


def build_dataclass(cls, values, source, section: str | None = None):
    """Build config dataclass ``cls`` from a mapping read from ``source``.

    The one way every YAML config is turned into its dataclass: an unknown key or a bad value
    raises :class:`DataError` naming the file and the field (``section.key`` when nested).
    """
    if not isinstance(values, dict):
        raise DataError(source, section, f"expected a mapping, got {type(values).__name__}")
    known = sorted(f.name for f in dataclasses.fields(cls) if f.init)
    hints = typing.get_type_hints(cls)
    for key, value in values.items():
        where = f"{section}.{key}" if section else key
        if key not in known:
            raise DataError(source, where, f"unknown key (known: {known})")
        problem = type_problem(value, hints.get(key, typing.Any))
        if problem:
            raise DataError(source, where, problem)
    try:
        return cls(**values)
    except (TypeError, ValueError) as err:
        raise DataError(source, section, str(err)) from err


def type_problem(value, hint) -> str | None:
    """Why ``value`` does not fit the annotation ``hint`` (None when it does).

    Strict where YAML is loose: ``2.5`` is not an int, ``"two"`` not a number, ``true`` neither,
    NaN no float.  Nested dataclasses and unknown annotations are left to the constructor.
    """
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        problems = [type_problem(value, a) for a in args if a is not type(None)]
        return None if any(p is None for p in problems) else problems[0]
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"expected a number, got {value!r}"
        return None if not math.isnan(value) else "expected a number, got NaN"
    if hint is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else f"expected an integer, got {value!r}"
    if hint is bool:
        return None if isinstance(value, bool) else f"expected true or false, got {value!r}"
    if hint is str:
        return None if isinstance(value, str) else f"expected a string, got {value!r}"
    if origin is tuple:
        if not isinstance(value, (tuple, list)):
            return f"expected a list, got {value!r}"
        item_hints = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(item_hints) != len(value):
            return f"expected {len(item_hints)} values, got {len(value)}"
        return next((f"item {i}: {p}" for i, (v, h) in enumerate(zip(value, item_hints))
                     if (p := type_problem(v, h))), None)
    return None
