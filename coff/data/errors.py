"""Typed input errors that name the file and the field."""
from __future__ import annotations


class DataError(ValueError):
    """Bad input data: says which file and which field, so the user can fix it."""

    def __init__(self, path, field: str | None, message: str):
        self.path, self.field = str(path), field
        where = f"{self.path}" + (f" [{field}]" if field else "")
        super().__init__(f"{where}: {message}")
