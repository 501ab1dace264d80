"""PCD point-cloud files as OPV2V (Open3D) writes them, read into coff's float32 ``(N, 4)``.

OPV2V stores LiDAR intensity in the colour channel: Open3D keeps colours as 8-bit packed RGB, so
OpenCOOD reads ``intensity = colors[:, 0] = R / 255``.  The writer therefore quantises intensity in
``[0, 1]`` to ``round(i * 255) / 255`` and stores it in R, G and B alike.  Read-back is bit-exact
for x, y, z (float32) and exact to the quantised intensity ``float32(R / 255)``.

The reader accepts ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF, column-major), with
either a packed ``rgb``/``rgba`` field (intensity = R / 255) or an explicit ``intensity`` / ``i``
field (values kept as stored).  Rows with NaN/Inf coordinates or intensity are dropped with a
warning naming the file and the count.
"""
from __future__ import annotations

import struct
import warnings
from pathlib import Path

import lzf
import numpy as np

from coff.data.errors import DataError

_NUMPY_TYPES = {
    ("F", 4): np.float32, ("F", 8): np.float64,
    ("U", 1): np.uint8, ("U", 2): np.uint16, ("U", 4): np.uint32, ("U", 8): np.uint64,
    ("I", 1): np.int8, ("I", 2): np.int16, ("I", 4): np.int32, ("I", 8): np.int64,
}
_ENCODINGS = ("ascii", "binary", "binary_compressed")
_INTENSITY_FIELDS = ("intensity", "i")
_COLOUR_FIELDS = ("rgb", "rgba")


# ----------------------------------------------------------------------------------- reading
def read_pcd(path: str | Path) -> np.ndarray:
    """Read a PCD file into float32 ``(N, 4)`` x, y, z, intensity (sensor frame)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DataError(path, None, f"cannot read PCD file: {err}") from err
    header, data_start = _parse_header(path, raw)
    table = _parse_data(path, header, raw[data_start:])
    return _to_points(path, table)


def _parse_header(path: Path, raw: bytes) -> tuple[dict, int]:
    """Header keys (upper case) -> values, and the byte offset where the data begins."""
    header: dict[str, list[str]] = {}
    offset = 0
    while offset < len(raw):
        end = raw.find(b"\n", offset)
        if end < 0:
            break
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return _check_header(path, header), offset
    raise DataError(path, "DATA", "header has no DATA line (not a PCD file, or truncated header)")


def _check_header(path: Path, header: dict[str, list[str]]) -> dict:
    """Validate field lists and counts; return the typed header."""
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise DataError(path, key, "missing from the PCD header")
    fields = header["FIELDS"]
    n = len(fields)
    counts = header.get("COUNT", ["1"] * n)
    for key, values in (("SIZE", header["SIZE"]), ("TYPE", header["TYPE"]), ("COUNT", counts)):
        if len(values) != n:
            raise DataError(path, key, f"{len(values)} entries for {n} FIELDS")
    try:
        sizes = [int(v) for v in header["SIZE"]]
        counts = [int(v) for v in counts]
        width = int(header.get("WIDTH", ["0"])[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        points = int(header["POINTS"][0]) if "POINTS" in header else width * height
    except (ValueError, IndexError) as err:
        raise DataError(path, "SIZE/COUNT/WIDTH/HEIGHT/POINTS", f"not an integer: {err}") from err
    encoding = (header["DATA"] or [""])[0].lower()
    if encoding not in _ENCODINGS:
        raise DataError(path, "DATA", f"unknown encoding {encoding!r}; expected one of {_ENCODINGS}")
    columns = []
    for i, (name, size, kind, count) in enumerate(zip(fields, sizes, header["TYPE"], counts)):
        if (kind.upper(), size) not in _NUMPY_TYPES:
            raise DataError(path, "TYPE", f"field {name!r} has unsupported TYPE {kind} SIZE {size}")
        unique = f"_pad{i}" if name == "_" else name  # PCL pads with fields named "_"
        columns.append((unique, np.dtype(_NUMPY_TYPES[kind.upper(), size]), count))
    if points < 0:
        raise DataError(path, "POINTS", f"negative point count {points}")
    if "POINTS" in header and "WIDTH" in header and width * height != points:
        raise DataError(path, "POINTS", f"POINTS {points} but WIDTH x HEIGHT = {width} x {height} = {width * height}")
    return {"columns": columns, "points": points, "encoding": encoding}


def _row_dtype(columns: list) -> np.dtype:
    return np.dtype([(name, dt) if count == 1 else (name, dt, (count,)) for name, dt, count in columns])


def _parse_data(path: Path, header: dict, body: bytes) -> np.ndarray:
    """The data section as a structured array with one record per point."""
    dtype, n = _row_dtype(header["columns"]), header["points"]
    if n == 0:
        return np.empty(0, dtype)
    if header["encoding"] == "binary":
        need = n * dtype.itemsize
        if len(body) < need:
            raise DataError(path, "DATA", f"truncated binary data: {len(body)} bytes for {n} points "
                                          f"of {dtype.itemsize} bytes ({need} needed)")
        if len(body) - need >= dtype.itemsize:  # a stray newline is fine, whole extra points are not
            raise DataError(path, "POINTS", f"the header says {n} points but the data holds "
                                            f"{len(body) // dtype.itemsize}: reading only {n} would drop the rest")
        return np.frombuffer(body[:need], dtype)
    if header["encoding"] == "binary_compressed":
        return _parse_compressed(path, header["columns"], dtype, n, body)
    return _parse_ascii(path, header["columns"], dtype, n, body)


def _parse_compressed(path: Path, columns: list, dtype: np.dtype, n: int, body: bytes) -> np.ndarray:
    if len(body) < 8:
        raise DataError(path, "DATA", "truncated binary_compressed data: no size header")
    compressed_size, uncompressed_size = struct.unpack("<II", body[:8])
    if len(body) - 8 < compressed_size:
        raise DataError(path, "DATA", f"truncated binary_compressed data: {len(body) - 8} of "
                                      f"{compressed_size} compressed bytes")
    if uncompressed_size != n * dtype.itemsize:
        raise DataError(path, "DATA", f"uncompressed size {uncompressed_size} does not match "
                                      f"{n} points x {dtype.itemsize} bytes")
    try:
        buffer = lzf.decompress(body[8:8 + compressed_size], uncompressed_size)
    except ValueError as err:
        raise DataError(path, "DATA", f"corrupt LZF data: {err}") from err
    if buffer is None or len(buffer) != uncompressed_size:
        raise DataError(path, "DATA", "corrupt LZF data: wrong decompressed size")
    # binary_compressed stores each field contiguously (column-major).
    table = np.empty(n, dtype)
    offset = 0
    for name, dt, count in columns:
        nbytes = n * count * dt.itemsize
        column = np.frombuffer(buffer[offset:offset + nbytes], dt)
        table[name] = column if count == 1 else column.reshape(n, count)
        offset += nbytes
    return table


def _parse_ascii(path: Path, columns: list, dtype: np.dtype, n: int, body: bytes) -> np.ndarray:
    width = sum(count for _, _, count in columns)
    try:
        values = np.array(body.decode("ascii").split(), dtype=np.float64)
    except (UnicodeDecodeError, ValueError) as err:
        raise DataError(path, "DATA", f"ascii data is not numeric: {err}") from err
    if values.size < n * width:
        raise DataError(path, "DATA", f"truncated ascii data: {values.size} values for {n} points "
                                      f"x {width} columns")
    if values.size > n * width:
        raise DataError(path, "POINTS", f"the header says {n} points but the data holds {values.size // width}: "
                                        f"reading only {n} would drop the rest")
    values = values.reshape(n, width)
    table = np.empty(n, dtype)
    col = 0
    for name, dt, count in columns:
        part = values[:, col:col + count]
        table[name] = (part[:, 0] if count == 1 else part).astype(dt)
        col += count
    return table


def _to_points(path: Path, table: np.ndarray) -> np.ndarray:
    """Structured table -> float32 (N, 4), dropping non-finite rows with a warning."""
    names = table.dtype.names
    for axis in "xyz":
        if axis not in names:
            raise DataError(path, "FIELDS", f"no {axis!r} field (fields are {' '.join(names)})")
    points = np.zeros((len(table), 4), dtype=np.float32)
    for k, axis in enumerate("xyz"):
        points[:, k] = table[axis]
    intensity = next((f for f in _INTENSITY_FIELDS if f in names), None)
    colour = next((f for f in _COLOUR_FIELDS if f in names), None)
    if intensity is not None:
        points[:, 3] = table[intensity]
    elif colour is not None:
        packed = np.ascontiguousarray(table[colour])
        if packed.dtype.itemsize != 4:
            raise DataError(path, colour, f"packed colour must be 4 bytes, got {packed.dtype}")
        red = (packed.view(np.uint32) >> 16) & 0xFF
        points[:, 3] = red.astype(np.float32) / np.float32(255.0)
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        dropped = int((~finite).sum())
        warnings.warn(f"{path}: dropped {dropped} of {len(points)} points with NaN/Inf values", stacklevel=3)
        points = points[finite]
    return points


# ----------------------------------------------------------------------------------- writing
def quantise_intensity(intensity: np.ndarray) -> np.ndarray:
    """Intensity in [0, 1] -> the uint8 R byte Open3D stores (clipped, rounded to 1/255)."""
    return np.round(np.clip(np.asarray(intensity, np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


def pack_rgb(red: np.ndarray, green: np.ndarray | None = None, blue: np.ndarray | None = None) -> np.ndarray:
    """uint8 channels -> float32 with the bits 0x00RRGGBB, as PCL/Open3D pack ``rgb``."""
    red = red.astype(np.uint32)
    green = red if green is None else green.astype(np.uint32)
    blue = red if blue is None else blue.astype(np.uint32)
    return ((red << 16) | (green << 8) | blue).astype(np.uint32).view(np.float32)


def write_pcd(path: str | Path, points: np.ndarray, encoding: str = "binary") -> None:
    """Write ``(N, 4)`` x, y, z, intensity as an Open3D-style PCD (fields ``x y z rgb``)."""
    path = Path(path)
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"write_pcd {path}: points must be (N, 4), got {points.shape}")
    if encoding not in _ENCODINGS:
        raise ValueError(f"write_pcd {path}: encoding must be one of {_ENCODINGS}, got {encoding!r}")
    table = np.empty(len(points), np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")]))
    table["x"], table["y"], table["z"] = points[:, 0], points[:, 1], points[:, 2]
    table["rgb"] = pack_rgb(quantise_intensity(points[:, 3]))
    body, encoding = _encode(table, encoding)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA {encoding}\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(header.encode("ascii") + body)


def _encode(table: np.ndarray, encoding: str) -> tuple[bytes, str]:
    if len(table) == 0:
        return b"", encoding
    if encoding == "binary":
        return table.tobytes(), encoding
    if encoding == "binary_compressed":
        columns = b"".join(np.ascontiguousarray(table[name]).tobytes() for name in table.dtype.names)
        compressed = lzf.compress(columns)
        if compressed is None:  # incompressible: LZF gives up, plain binary is just as valid
            return table.tobytes(), "binary"
        return struct.pack("<II", len(compressed), len(columns)) + compressed, encoding
    # ascii: 9 significant digits round-trip any float32, including the tiny (often subnormal)
    # floats that packed rgb bits make.
    lines = [" ".join(f"{float(v):.9g}" for v in row) for row in table.tolist()]
    return ("\n".join(lines) + "\n").encode("ascii"), encoding
