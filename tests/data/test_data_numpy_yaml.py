"""Restricted numpy YAML loader: V2V4Real's real encoding loads, plain YAML is untouched, and
everything that could run code or is malformed is a DataError naming the key path."""
from __future__ import annotations

import base64

import numpy as np
import pytest
import yaml

from coff.data.errors import DataError
from coff.data.numpy_yaml import load_yaml_file, load_yaml_text

# ---------------------------------------------------------------------------------- fixtures
def dtype_yaml(code: str, order: str = "<", names: str = "null, null, null") -> str:
    """A pickled numpy dtype in flow style; ``names`` is the (subarray, names, fields) part."""
    return (f"!!python/object/apply:numpy.dtype {{args: [{code}, false, true], "
            f"state: !!python/tuple [3, '{order}', {names}, -1, -1, 0]}}")


def scalar_yaml(dtype: str, b64: str = "AAAAAAAA+D8=", core: str = "core") -> str:
    return f"!!python/object/apply:numpy.{core}.multiarray.scalar [{dtype}, !!binary {b64}]"


# Hand-written numpy-1 spelling, as in the published V2V4Real files: 1.5 as a little-endian f8.
NUMPY1_SCALAR = """\
ego_speed: !!python/object/apply:numpy.core.multiarray.scalar
- !!python/object/apply:numpy.dtype
  args:
  - f8
  - false
  - true
  state: !!python/tuple
  - 3
  - <
  - null
  - null
  - null
  - -1
  - -1
  - 0
- !!binary |
  AAAAAAAA+D8=
"""


def v2v4real_frame(rng: np.random.Generator) -> dict:
    """A dict shaped like a V2V4Real per-frame yaml, with the numpy types its tooling dumps."""
    def f64(*shape):
        return [f64(*shape[1:]) for _ in range(shape[0])] if len(shape) > 1 else \
            [np.float64(v) for v in rng.normal(size=shape[0])]

    vehicles = {vid: {"angle": [0, np.float64(rng.uniform(-180, 180)), 0], "ass_id": 3 + vid,
                      "center": f64(3), "extent": f64(3), "location": f64(3), "obj_type": "Car"}
                for vid in (0, 12, 40)}
    return {"lidar_pose": f64(4, 4), "true_ego_pos": f64(4, 4), "ego_speed": np.float64(rng.uniform(0, 60)),
            "vehicles": vehicles, "points_range": rng.normal(size=(2, 3)),
            "fortran": np.asfortranarray(rng.normal(size=(3, 2)).astype(np.float32)),
            "empty": np.zeros((0, 7)), "intensity": np.float32(0.25), "frame": np.int64(-68),
            "mask": np.array([True, False]), "flag": np.bool_(True), "big_endian": np.arange(3, dtype=">i4")}


def assert_same(loaded, expected, where="doc"):
    """Equal values AND equal types/dtypes, recursively (np.float64 == float would hide a bug)."""
    assert type(loaded) is type(expected), where
    if isinstance(expected, dict):
        assert sorted(loaded) == sorted(expected), where
        for key in expected:
            assert_same(loaded[key], expected[key], f"{where}.{key}")
    elif isinstance(expected, (list, tuple)):
        assert len(loaded) == len(expected), where
        for i, (a, b) in enumerate(zip(loaded, expected)):
            assert_same(a, b, f"{where}[{i}]")
    elif isinstance(expected, np.ndarray):
        assert loaded.dtype == expected.dtype and loaded.shape == expected.shape, where
        np.testing.assert_array_equal(loaded, expected, err_msg=where)
        assert loaded.flags.writeable, where
    else:
        assert loaded == expected, where
        if isinstance(expected, np.generic):
            assert loaded.dtype == expected.dtype, where


@pytest.fixture
def frame():
    return v2v4real_frame(np.random.default_rng(7))


# ---------------------------------------------------------------------------- real encodings
def test_numpy2_dump_round_trips(frame, tmp_path):
    text = yaml.dump(frame)  # V2V4Real's own way of writing a frame
    assert "numpy._core.multiarray.scalar" in text and "numpy._core.multiarray._reconstruct" in text
    assert "*id001" in text  # the dtype is shared by alias
    path = tmp_path / "000068.yaml"
    path.write_text(text)
    loaded = load_yaml_file(path)
    assert_same(loaded, frame)
    assert loaded["fortran"].flags["F_CONTIGUOUS"]
    assert_same(load_yaml_text(text.encode(), "bytes.yaml"), frame)


def test_numpy1_spelling_loads(frame):
    text = yaml.dump(frame).replace("numpy._core.multiarray", "numpy.core.multiarray")
    assert "numpy._core" not in text and "numpy.core.multiarray.scalar" in text
    assert_same(load_yaml_text(text, "numpy1.yaml"), frame)


def test_hand_written_numpy1_scalar():
    loaded = load_yaml_text(NUMPY1_SCALAR, "v2v4real.yaml")
    assert loaded == {"ego_speed": 1.5}
    assert type(loaded["ego_speed"]) is np.float64


def test_byteorder_from_state_is_applied():
    text = "x: " + scalar_yaml(dtype_yaml("f8", order=">"), b64="P/gAAAAAAAA=")  # 1.5 big-endian
    assert load_yaml_text(text, "be.yaml")["x"] == 1.5


# -------------------------------------------------------------------------------- plain yaml
@pytest.mark.parametrize("text", [
    "a: 1\nb: [1.5, -2, .inf, null, true, 'x']\nc: {d: 2020-01-02, e: 0x1f, f: !!binary aGk=}\n",
    "base: &b {x: 1, y: 2}\nderived:\n  <<: *b\n  y: 3\nlist: [*b, *b]\n",
    "- !!set {a, b}\n- !!omap [k: 1, j: 2]\n- !!str 12\n- ~\n",
    "",
    "3.25\n",
])
def test_plain_yaml_matches_safe_load(text):
    assert load_yaml_text(text, "plain.yaml") == yaml.safe_load(text)


def test_pure_python_safe_loader_fallback(monkeypatch, frame):
    """Without libyaml the loader subclasses SafeLoader and must behave the same."""
    import importlib

    import coff.data.numpy_yaml as module

    monkeypatch.delattr(yaml, "CSafeLoader")
    try:
        fallback = importlib.reload(module)
        assert fallback._DatasetLoader.__mro__[1] is yaml.SafeLoader
        assert_same(fallback.load_yaml_text(yaml.dump(frame), "py.yaml"), frame)
        with pytest.raises(DataError, match=r"\[a\.b\]: python tag"):
            fallback.load_yaml_text("a: {b: !!python/object/apply:os.system [ls]}", "py.yaml")
    finally:
        monkeypatch.undo()
        importlib.reload(module)


def test_plain_tuple_tag_is_a_tuple():
    assert load_yaml_text("t: !!python/tuple [1, a]", "t.yaml") == {"t": (1, "a")}


# ------------------------------------------------------------------------- hostile/malformed
def refused(text, field, *message_parts):
    with pytest.raises(DataError) as info:
        load_yaml_text(text, "bad.yaml")
    err = info.value
    assert (err.path, err.field) == ("bad.yaml", field), str(err)
    for part in message_parts:
        assert part in str(err), str(err)
    return err


def test_os_system_is_refused_and_never_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    marker = tmp_path / "SOMEFILE"
    text = f'vehicles:\n  12:\n    angle: [0, !!python/object/apply:os.system ["touch {marker}"], 0]\n'
    refused(text, "vehicles.12.angle[1]", "python tag 'tag:yaml.org,2002:python/object/apply:os.system'",
            "not allowed in a dataset file")
    assert not marker.exists()


@pytest.mark.parametrize("text, field, message", [
    ("lidar_pose: [[0, 1, !!python/name:os.system '']]", "lidar_pose[0][2]", "python/name:os.system"),
    ("a: {b: !!python/object/new:builtins.dict [[[k, v]]]}", "a.b", "python/object/new:builtins.dict"),
    ("m: !!python/module:os ''", "m", "python/module:os"),
    ("x: !!python/object/apply:numpy.load ['f.npy']", "x", "python/object/apply:numpy.load"),
    ("x: !!python/name:numpy.ndarray ''", "x", "python/name:numpy.ndarray"),
    ("x: !foo 3", "x", "unknown tag '!foo'"),
    ("- ok\n- {k: !!python/object:collections.OrderedDict {}}", "[1].k", "python/object:collections"),
])
def test_other_python_and_unknown_tags_are_refused(text, field, message):
    refused(text, field, message, "not allowed in a dataset file")


@pytest.mark.parametrize("value, message", [
    (scalar_yaml(dtype_yaml("O", "|")), "dtype 'O' not allowed (only bool, int, uint, float)"),
    (scalar_yaml(dtype_yaml("O8", "|")), "dtype 'O8' not allowed"),
    (scalar_yaml(dtype_yaml("U8")), "dtype 'U8' not allowed"),
    (scalar_yaml(dtype_yaml("M8")), "dtype 'M8' not allowed"),
    (scalar_yaml(dtype_yaml("c16")), "dtype 'c16' not allowed"),
    (scalar_yaml(dtype_yaml("V8", "|")), "dtype 'V8' not allowed"),
    (scalar_yaml(dtype_yaml("f8"), b64="AAAAAAA="), "scalar of dtype float64 needs 8 bytes, got 5"),
    (scalar_yaml(dtype_yaml("f8"), b64="AAAAAAAA+D8"), "invalid base64"),
    (scalar_yaml(dtype_yaml("f8", order="?")), "unsupported state"),
    (scalar_yaml(dtype_yaml("f8"), core="_core").replace("scalar", "fromstring"), "python tag"),
    (scalar_yaml("!!python/object/apply:numpy.dtype [f8, false, true]"), "expected args [code, false, true]"),
    (scalar_yaml("[f8, false, true]"), "expected a numpy dtype"),
])
def test_bad_numpy_scalars_are_refused(value, message):
    refused(f"vehicles:\n  12:\n    angle: [0, {value}, 0]\n", "vehicles.12.angle[1]", message)


def test_structured_dtype_state_is_refused():
    structured = dtype_yaml("f8", "|", names="null, !!python/tuple [a], {a: !!python/tuple [f8, 0]}")
    refused(f"ego_speed: {scalar_yaml(structured)}", "ego_speed", "structured or subarray dtypes are not allowed")
    subarray = dtype_yaml("f8", "|", names="!!python/tuple [f8, !!python/tuple [2]], null, null")
    refused(f"ego_speed: {scalar_yaml(subarray)}", "ego_speed", "structured or subarray dtypes are not allowed")


def test_array_bytes_must_match_shape():
    text = yaml.dump({"points_range": np.zeros((2, 3))})
    data = base64.b64encode(bytes(48)).decode()
    assert data in text
    refused(text.replace(data, base64.b64encode(bytes(40)).decode()), "points_range",
            "array of shape (2, 3) and dtype float64 needs 48 bytes, got 40")


def test_array_shape_and_args_are_checked():
    text = yaml.dump({"a": np.zeros(2)})
    refused(text.replace("  - !!python/tuple\n    - 2\n", "  - !!python/tuple\n    - -2\n"), "a",
            "non-negative integers")
    refused(text.replace("numpy.ndarray", "builtins.dict"), "a", "must be !!python/name:numpy.ndarray")


def test_refusal_inside_an_alias_names_the_anchor_path():
    text = (f"first: [{scalar_yaml('&d ' + dtype_yaml('O', '|'))}]\n"
            f"second: {scalar_yaml('*d')}\n")
    refused(text, "first[0]", "dtype 'O' not allowed")
    array_as_byteorder = yaml.dump({"a": np.zeros(2)}).replace("a: !!python", "a: &arr !!python") \
        + "b: " + scalar_yaml(dtype_yaml("f8", order="*arr").replace("'*arr'", "*arr")) + "\n"
    refused(array_as_byteorder, "b", "dtype state: expected a plain value, got ndarray")
    hostile = "a: &x [1, !!python/name:builtins.eval '']\nb: *x\n"
    refused(hostile, "a[1]", "python/name:builtins.eval")


def test_shared_dtype_alias_loads():
    text = f"a: {scalar_yaml('&d ' + dtype_yaml('f4'), b64='AADAPw==')}\nb: [{scalar_yaml('*d', b64='AAAgQA==')}]\n"
    loaded = load_yaml_text(text, "alias.yaml")
    assert loaded == {"a": 1.5, "b": [2.5]} and type(loaded["b"][0]) is np.float32


def test_bad_plain_values_name_their_path():
    refused("a:\n  b: [1, !!int abc]\n", "a.b[1]", "invalid value")


def test_syntax_error_has_no_field():
    err = refused("a: [1, 2\nb: 3\n", None, "invalid yaml")
    assert err.field is None


def test_missing_file(tmp_path):
    path = tmp_path / "nope.yaml"
    with pytest.raises(DataError) as info:
        load_yaml_file(path)
    assert info.value.path == str(path) and info.value.field is None
    assert "cannot read yaml" in str(info.value)
