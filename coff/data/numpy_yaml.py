"""Restricted YAML loader for V2V4Real per-frame files, which hold pickled numpy values.

V2V4Real's tooling writes its yaml with plain ``yaml.dump``, so every numpy scalar and array in
it is a Python-object tag (pickle's reduce protocol spelled in YAML).  PyYAML can only read those
with its unsafe loaders, which import and call whatever the file names: a dataset file downloaded
from somewhere would then be able to run code.  This loader reads the same files without that
power: it is a safe loader (``CSafeLoader`` when libyaml is there, else ``SafeLoader``) that
also rebuilds exactly the few numpy objects the dumper writes, from their bytes, and nothing else.

Accepted Python tags (``tag:yaml.org,2002:`` omitted; ``numpy.core`` is numpy 1's spelling,
``numpy._core`` numpy 2's, both load):

* ``python/object/apply:numpy.{core,_core}.multiarray.scalar`` ``[dtype, !!binary raw]``
  -> a numpy scalar; ``raw`` must be exactly one item.
* ``python/object/apply:numpy.dtype`` ``{args: [code, false, true],
  state: (3, byteorder, None, None, None, -1, -1, 0)}`` -> a bool, int, uint or float dtype
  (never object, string, void/structured, datetime...), with the state's byte order.
* ``python/object/apply:numpy.{core,_core}.multiarray._reconstruct``
  ``{args: [numpy.ndarray, (0,), b'b'], state: (1, shape, dtype, fortran, raw)}`` -> an array
  (a copy, so it is writable); ``raw`` must hold exactly ``prod(shape)`` items.
* ``python/name:numpy.ndarray``, only as that first ``_reconstruct`` argument.
* ``python/tuple`` -> a tuple (of values that are themselves allowed).

Every other Python tag and every unknown tag is refused before anything is built: the loader
never imports a module nor calls a function named by the file.  Plain YAML loads exactly as
``yaml.load(text, Loader=yaml.CSafeLoader)`` would.  Every error is a
:class:`~coff.data.errors.DataError` naming the file and the key path of the bad value
(``vehicles.12.angle[1]``).
"""
from __future__ import annotations

import base64
import binascii
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from coff.data.errors import DataError

__all__ = ["load_yaml_file", "load_yaml_text"]

_YAML = "tag:yaml.org,2002:"
_PYTHON = _YAML + "python/"
_TUPLE = _PYTHON + "tuple"
_NDARRAY_NAME = _PYTHON + "name:numpy.ndarray"
_DTYPE = _PYTHON + "object/apply:numpy.dtype"
_SCALARS = {_PYTHON + f"object/apply:numpy.{core}.multiarray.scalar" for core in ("core", "_core")}
_RECONSTRUCTS = {_PYTHON + f"object/apply:numpy.{core}.multiarray._reconstruct" for core in ("core", "_core")}
_BINARY, _NULL, _MERGE, _VALUE = _YAML + "binary", _YAML + "null", _YAML + "merge", _YAML + "value"
_SEQUENCES = {_YAML + "seq", _TUPLE}
_PLAIN = {_YAML + kind for kind in ("str", "int", "float", "bool", "null")}
_PLAIN_TYPES = (str, int, float, bool, type(None))
# A dtype code as numpy pickles the plain numeric types ('f8', 'i4', 'b1'); matching it before
# np.dtype() sees it keeps structured, subarray and datetime spellings out.
_DTYPE_CODE = re.compile(r"[biuf]\d{1,2}")
_ALLOWED_KINDS = "biuf"
_BYTEORDERS = ("<", ">", "|", "=")


class _Refused(Exception):
    """A value this loader will not build; the caller adds the file and key path."""


def _construct_python_tuple(loader, node):
    return tuple(loader.construct_sequence(node, deep=True))


_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _DatasetLoader(_SAFE_LOADER):
    """Safe loader plus the numpy tags; numpy values are built before the safe construction.

    Building them first, while walking the node graph with the key path, is what lets every
    refusal name its key path: PyYAML's constructor does not know where in the document it is.
    The safe construction that follows finds them in ``constructed_objects`` and never sees
    their tags.
    """

    def __init__(self, stream, source):
        super().__init__(stream)
        self._source = source
        self._paths: dict[tuple[int, int], str | None] = {}  # node start -> key path, for late errors

    # ------------------------------------------------------------------------------ document
    def load_document(self) -> Any:
        try:
            root = self.get_single_node()
        except yaml.YAMLError as err:
            raise DataError(self._source, None, f"invalid yaml: {err}") from err
        if root is None:
            return None
        self._check_graph(root)
        try:
            return self.construct_document(root)
        except (yaml.YAMLError, ValueError, TypeError, AttributeError, KeyError) as err:
            raise DataError(self._source, self._path_of_error(err), f"invalid value: {err}") from err

    def _path_of_error(self, err) -> str | None:
        for mark in (getattr(err, "problem_mark", None), getattr(err, "context_mark", None)):
            if mark is not None and (mark.line, mark.column) in self._paths:
                return self._paths[(mark.line, mark.column)]
        return None

    def _check_graph(self, root: Node) -> None:
        # Iterative pre-order, so an aliased node is checked (and named) where its anchor is,
        # and a deep or recursive document cannot exhaust the Python stack.
        seen: set[Node] = set()
        stack: list[tuple[Node, str | None]] = [(root, None)]
        while stack:
            node, path = stack.pop()
            if node in seen:
                continue
            seen.add(node)
            self._paths.setdefault((node.start_mark.line, node.start_mark.column), path)
            try:
                children = self._check_node(node, path)
            except _Refused as err:
                raise DataError(self._source, path, str(err)) from None
            stack.extend(reversed(children))

    def _check_node(self, node: Node, path: str | None) -> list[tuple[Node, str | None]]:
        if node in self.constructed_objects:
            return []
        build = _NUMPY_BUILDERS.get(node.tag)
        if build is not None:
            self.constructed_objects[node] = build(self, node)
            return []
        _check_tag(node.tag, self.yaml_constructors)
        if isinstance(node, ScalarNode):
            self._plain(node)
            return []
        if isinstance(node, SequenceNode):
            return [(child, f"{path}[{i}]" if path else f"[{i}]") for i, child in enumerate(node.value)]
        return _mapping_children(node, path)

    def _plain(self, node: Node) -> Any:
        # The safe constructors raise whatever their parsing raises ('!!int abc' is a
        # ValueError, a bad '!!timestamp' an AttributeError); all of it is a bad value here.
        try:
            return self.construct_object(node)
        except Exception as err:  # noqa: BLE001 - any failure of the safe constructors is bad data
            raise _Refused(f"invalid value: {err}") from err

    # --------------------------------------------------------------------- numpy building blocks
    def _leaf(self, node: Node, what: str) -> Any:
        if node in self.constructed_objects:
            value = self.constructed_objects[node]
            # an alias may point at anything built earlier, e.g. an array, which would make
            # the comparisons that follow ambiguous rather than false
            if type(value) not in _PLAIN_TYPES:
                raise _Refused(f"{what}: expected a plain value, got {type(value).__name__}")
            return value
        if not isinstance(node, ScalarNode) or node.tag not in _PLAIN:
            raise _Refused(f"{what}: expected a plain value, got {_describe(node)}")
        return self._plain(node)

    def _bytes(self, node: Node, what: str) -> bytes:
        if node in self.constructed_objects:
            value = self.constructed_objects[node]
        elif isinstance(node, ScalarNode) and node.tag == _BINARY:
            try:  # the same decoding as PyYAML's !!binary, with a message that says what broke
                value = base64.decodebytes(node.value.encode("ascii"))
            except (binascii.Error, UnicodeEncodeError) as err:
                raise _Refused(f"{what}: invalid base64 ({err})") from None
            self.constructed_objects[node] = value
        else:
            raise _Refused(f"{what}: expected !!binary bytes, got {_describe(node)}")
        if not isinstance(value, bytes):
            raise _Refused(f"{what}: expected !!binary bytes, got {type(value).__name__}")
        return value

    def _items(self, node: Node, what: str, length: int | None = None) -> list:
        if not isinstance(node, SequenceNode) or node.tag not in _SEQUENCES:
            raise _Refused(f"{what}: expected a sequence, got {_describe(node)}")
        if length is not None and len(node.value) != length:
            raise _Refused(f"{what}: expected {length} entries, got {len(node.value)}")
        return node.value

    def _apply_parts(self, node: Node, what: str) -> tuple[list, Node | None]:
        """The ``args`` and ``state`` nodes of an ``object/apply`` tag, in either of its forms."""
        if isinstance(node, SequenceNode):
            return node.value, None
        if not isinstance(node, MappingNode):
            raise _Refused(f"{what}: expected args and state, got {_describe(node)}")
        parts = {}
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, ScalarNode) else None
            if key not in ("args", "state") or key in parts:
                raise _Refused(f"{what}: unexpected entry {key!r} (only args and state are allowed)")
            parts[key] = value_node
        if "args" not in parts:
            raise _Refused(f"{what}: missing args")
        return self._items(parts["args"], f"{what} args"), parts.get("state")

    def _dtype(self, node: Node) -> np.dtype:
        if node in self.constructed_objects:
            value = self.constructed_objects[node]
            if not isinstance(value, np.dtype):
                raise _Refused(f"expected a numpy dtype, got {type(value).__name__}")
            return value
        if node.tag != _DTYPE:
            raise _Refused(f"expected a numpy dtype, got {_describe(node)}")
        value = self._build_dtype(node)
        self.constructed_objects[node] = value
        return value

    def _build_dtype(self, node: Node) -> np.dtype:
        args, state = self._apply_parts(node, "dtype")
        if len(args) != 3 or state is None:
            raise _Refused("dtype: expected args [code, false, true] and a state")
        code, align, copy = (self._leaf(arg, "dtype args") for arg in args)
        if not isinstance(code, str) or not _DTYPE_CODE.fullmatch(code):
            raise _Refused(f"dtype {code!r} not allowed (only bool, int, uint, float)")
        if align is not False or copy is not True:
            raise _Refused(f"dtype {code!r}: expected args [code, false, true], got [{code!r}, {align!r}, {copy!r}]")
        try:
            dtype = np.dtype(code)
        except TypeError as err:
            raise _Refused(f"dtype {code!r} is not a numpy dtype ({err})") from None
        if dtype.kind not in _ALLOWED_KINDS:
            raise _Refused(f"dtype {code!r} not allowed (only bool, int, uint, float)")
        items = self._items(state, "dtype state", 8)
        # (subarray, names, fields): anything there makes a structured or subarray dtype
        if not all(isinstance(item, ScalarNode) and item.tag == _NULL for item in items[2:5]):
            raise _Refused(f"dtype {code!r}: structured or subarray dtypes are not allowed")
        return _apply_dtype_state(dtype, [self._leaf(item, "dtype state") for item in items])

    def _build_scalar(self, node: Node) -> np.generic:
        args, state = self._apply_parts(node, "numpy scalar")
        if len(args) != 2 or state is not None:
            raise _Refused("numpy scalar: expected [dtype, bytes]")
        dtype, raw = self._dtype(args[0]), self._bytes(args[1], "numpy scalar")
        if len(raw) != dtype.itemsize:
            raise _Refused(f"scalar of dtype {dtype} needs {dtype.itemsize} bytes, got {len(raw)}")
        return np.frombuffer(raw, dtype)[0]

    def _build_array(self, node: Node) -> np.ndarray:
        args, state = self._apply_parts(node, "numpy array")
        if len(args) != 3 or state is None:
            raise _Refused("numpy array: expected args [numpy.ndarray, (0,), b'b'] and a state")
        self._check_reconstruct_args(args)
        version, shape_node, dtype_node, fortran_node, raw_node = self._items(state, "numpy array state", 5)
        if self._leaf(version, "numpy array state") != 1:
            raise _Refused("numpy array: unsupported state version (expected 1)")
        shape = self._shape(shape_node)
        dtype, fortran = self._dtype(dtype_node), self._leaf(fortran_node, "numpy array fortran flag")
        raw = self._bytes(raw_node, "numpy array")
        if not isinstance(fortran, bool):
            raise _Refused(f"numpy array: fortran flag must be true or false, got {fortran!r}")
        needed = math.prod(shape) * dtype.itemsize
        if len(raw) != needed:
            raise _Refused(f"array of shape {shape} and dtype {dtype} needs {needed} bytes, got {len(raw)}")
        # order="K" keeps a Fortran array Fortran-ordered, as unpickling it would
        return np.frombuffer(raw, dtype).reshape(shape, order="F" if fortran else "C").copy(order="K")

    def _check_reconstruct_args(self, args: list) -> None:
        # These three only ever make numpy's empty placeholder array; anything else is not
        # what the dumper writes, so it is not trusted.
        cls, placeholder_shape, placeholder_type = args
        if not (isinstance(cls, ScalarNode) and cls.tag == _NDARRAY_NAME and cls.value == ""):
            raise _Refused(f"numpy array: first argument must be !!python/name:numpy.ndarray, got {_describe(cls)}")
        shape = [self._leaf(item, "numpy array args") for item in self._items(placeholder_shape, "numpy array args")]
        if shape != [0] or self._bytes(placeholder_type, "numpy array args") != b"b":
            raise _Refused("numpy array: expected args [numpy.ndarray, (0,), b'b']")

    def _shape(self, node: Node) -> tuple[int, ...]:
        shape = tuple(self._leaf(item, "numpy array shape") for item in self._items(node, "numpy array shape"))
        if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
            raise _Refused(f"numpy array: shape entries must be non-negative integers, got {shape}")
        return shape


_DatasetLoader.add_constructor(_TUPLE, _construct_python_tuple)
_NUMPY_BUILDERS = {_DTYPE: _DatasetLoader._dtype,
                   **{tag: _DatasetLoader._build_scalar for tag in _SCALARS},
                   **{tag: _DatasetLoader._build_array for tag in _RECONSTRUCTS}}


def _apply_dtype_state(dtype: np.dtype, state: list) -> np.dtype:
    # Plain numeric dtypes always pickle as (3, order, None, None, None, -1, -1, 0); other sizes,
    # alignments or flags belong to dtypes this loader does not build.
    if state[0] != 3 or state[1] not in _BYTEORDERS or state[5:] != [-1, -1, 0]:
        raise _Refused(f"dtype {dtype}: unsupported state {tuple(state)}")
    return dtype.newbyteorder(state[1])


def _check_tag(tag: str, constructors: dict) -> None:
    if tag in constructors and tag is not None:
        return
    if tag.startswith(_PYTHON):
        raise _Refused(f"python tag {tag!r} is not allowed in a dataset file")
    raise _Refused(f"unknown tag {tag!r} is not allowed in a dataset file")


def _mapping_children(node: MappingNode, path: str | None) -> list[tuple[Node, str | None]]:
    children = []
    for key_node, value_node in node.value:
        key = key_node.value if isinstance(key_node, ScalarNode) else f"<{key_node.id} key>"
        child_path = f"{path}.{key}" if path else key
        # '<<' and '=' keys are rewritten by the safe constructor itself; they have no
        # constructor of their own, so checking them as values would refuse valid YAML.
        if key_node.tag not in (_MERGE, _VALUE):
            children.append((key_node, child_path))
        children.append((value_node, child_path))
    return children


def _describe(node: Node) -> str:
    return f"{node.id} tagged {node.tag!r}"


def load_yaml_text(text: str | bytes, source: str | Path) -> Any:
    """Parse a dataset yaml document; ``source`` only names it in error messages."""
    raw = text.encode("utf-8") if isinstance(text, str) else text
    if b"!" not in raw:  # no tag at all (OPV2V, coff): nothing to refuse, and the plain loader is 1.5x faster
        return _load_untagged(raw, source)
    try:  # the pure-Python reader already decodes bytes here
        loader = _DatasetLoader(text, source)
    except yaml.YAMLError as err:
        raise DataError(source, None, f"invalid yaml: {err}") from err
    try:
        return loader.load_document()
    finally:
        loader.dispose()


def _load_untagged(raw: bytes, source: str | Path) -> Any:
    try:
        return yaml.load(raw, Loader=_SAFE_LOADER)
    except yaml.YAMLError as err:
        raise DataError(source, None, f"invalid yaml: {err}") from err
    except (ValueError, TypeError, AttributeError) as err:  # e.g. an implicit timestamp that is no date
        raise DataError(source, None, f"invalid value: {err}") from err


def load_yaml_file(path: str | Path) -> Any:
    """Read and parse a dataset yaml file (see the module docstring for what it accepts)."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise DataError(path, None, f"cannot read yaml: {err}") from err
    return load_yaml_text(data, path)
