"""Typed input errors that name the file and the field."""
from __future__ import annotations

import dataclasses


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
    for key in values:
        if key not in known:
            raise DataError(source, f"{section}.{key}" if section else key, f"unknown key (known: {known})")
    try:
        return cls(**values)
    except (TypeError, ValueError) as err:
        raise DataError(source, section, str(err)) from err
