"""PCD reader/writer: round trips, cross-checks against pypcd4, and bad input."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from pypcd4 import Encoding, PointCloud

from coff.data.errors import DataError
from coff.data.pcd import pack_rgb, quantise_intensity, read_pcd, write_pcd


def _cloud(n: int = 500, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    points = rng.normal(scale=30.0, size=(n, 4)).astype(np.float32)
    points[:, 3] = rng.uniform(0, 1, n)
    return points


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed", "ascii"])
def test_write_read_round_trip_is_bit_exact_for_xyz(tmp_path, encoding):
    points = _cloud()
    write_pcd(tmp_path / "a.pcd", points, encoding=encoding)
    back = read_pcd(tmp_path / "a.pcd")
    assert back.dtype == np.float32 and back.shape == points.shape
    assert np.array_equal(back[:, :3].view(np.uint32), points[:, :3].view(np.uint32))
    expected_i = (np.round(points[:, 3].astype(np.float64) * 255) / 255).astype(np.float32)
    assert np.array_equal(back[:, 3], expected_i)


def test_intensity_quantisation_clips_and_rounds():
    assert quantise_intensity(np.array([-0.5, 0.0, 0.5, 1 / 255 * 0.49, 1.0, 7.0])).tolist() == [0, 0, 128, 0, 255, 255]


def test_header_is_open3d_style(tmp_path):
    write_pcd(tmp_path / "a.pcd", _cloud(3))
    header = (tmp_path / "a.pcd").read_bytes().split(b"DATA binary\n")[0].decode()
    assert "FIELDS x y z rgb" in header and "SIZE 4 4 4 4" in header and "TYPE F F F F" in header
    assert "POINTS 3" in header


@pytest.mark.parametrize("encoding", [Encoding.BINARY, Encoding.BINARY_COMPRESSED, Encoding.ASCII])
def test_reads_pypcd4_files_with_intensity_field(tmp_path, encoding):
    points = _cloud(300, seed=1)
    PointCloud.from_xyzi_points(points).save(tmp_path / "p.pcd", encoding=encoding)
    back = read_pcd(tmp_path / "p.pcd")
    if encoding == Encoding.ASCII:  # pypcd4 writes ascii with %.10f, so compare to that precision
        np.testing.assert_allclose(back, points, atol=1e-6)
    else:
        assert np.array_equal(back, points)


def test_reads_pypcd4_packed_rgb_as_intensity(tmp_path):
    points = _cloud(200, seed=2)
    red = quantise_intensity(points[:, 3])
    rgb = PointCloud.encode_rgb(np.stack([red, np.zeros_like(red), np.full_like(red, 7)], axis=1))
    cloud = PointCloud.from_points([points[:, 0], points[:, 1], points[:, 2], rgb],
                                   ("x", "y", "z", "rgb"), (np.float32,) * 4)
    cloud.save(tmp_path / "p.pcd", encoding=Encoding.BINARY_COMPRESSED)
    back = read_pcd(tmp_path / "p.pcd")
    assert np.array_equal(back[:, :3], points[:, :3])
    assert np.array_equal(back[:, 3], red.astype(np.float32) / np.float32(255))


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed"])
def test_pypcd4_reads_our_files(tmp_path, encoding):
    points = _cloud(400, seed=3)
    write_pcd(tmp_path / "a.pcd", points, encoding=encoding)
    cloud = PointCloud.from_path(tmp_path / "a.pcd")
    assert cloud.fields == ("x", "y", "z", "rgb")
    xyz = cloud.numpy(("x", "y", "z"))
    assert np.array_equal(xyz, points[:, :3])
    rgb = PointCloud.decode_rgb(cloud.numpy(("rgb",)).astype(np.float32).ravel())
    red = quantise_intensity(points[:, 3])
    assert np.array_equal(rgb[:, 0], red) and np.array_equal(rgb[:, 1], red) and np.array_equal(rgb[:, 2], red)


def test_rgba_unsigned_field_and_extra_fields(tmp_path):
    n = 5
    xyz = np.arange(n * 3, dtype=np.float32).reshape(n, 3)
    packed = pack_rgb(np.array([0, 51, 102, 204, 255], np.uint8)).view(np.uint32)
    header = (f"VERSION 0.7\nFIELDS x y z rgba ring\nSIZE 4 4 4 4 2\nTYPE F F F U U\nCOUNT 1 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary\n").encode()
    table = np.zeros(n, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgba", "<u4"), ("ring", "<u2")])
    table["x"], table["y"], table["z"], table["rgba"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], packed
    (tmp_path / "a.pcd").write_bytes(header + table.tobytes())
    back = read_pcd(tmp_path / "a.pcd")
    assert np.array_equal(back[:, :3], xyz)
    np.testing.assert_allclose(back[:, 3], [0, 0.2, 0.4, 0.8, 1.0], atol=1e-7)


def test_truncated_binary_names_file_and_field(tmp_path):
    write_pcd(tmp_path / "a.pcd", _cloud(100))
    raw = (tmp_path / "a.pcd").read_bytes()
    (tmp_path / "a.pcd").write_bytes(raw[:-10])
    with pytest.raises(DataError, match=r"a\.pcd \[DATA\].*truncated"):
        read_pcd(tmp_path / "a.pcd")


def test_truncated_and_corrupt_compressed(tmp_path):
    grid = np.zeros((400, 4), np.float32)  # repetitive, so LZF really compresses it
    grid[:, 0] = np.arange(400) % 10
    write_pcd(tmp_path / "a.pcd", grid, encoding="binary_compressed")
    raw = (tmp_path / "a.pcd").read_bytes()
    assert b"DATA binary_compressed\n" in raw
    (tmp_path / "t.pcd").write_bytes(raw[:-20])
    with pytest.raises(DataError, match=r"t\.pcd \[DATA\].*truncated"):
        read_pcd(tmp_path / "t.pcd")
    start = raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
    corrupt = bytearray(raw)
    corrupt[start:start + 40] = b"\xff" * 40  # back-references before the buffer start
    (tmp_path / "c.pcd").write_bytes(bytes(corrupt))
    with pytest.raises(DataError, match=r"c\.pcd \[DATA\]"):
        read_pcd(tmp_path / "c.pcd")


def test_header_errors_name_the_field(tmp_path):
    (tmp_path / "garbage.pcd").write_bytes(b"\x00\x01 not a pcd at all")
    with pytest.raises(DataError, match=r"garbage\.pcd \[DATA\]"):
        read_pcd(tmp_path / "garbage.pcd")
    (tmp_path / "nox.pcd").write_bytes(b"FIELDS a y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 0\nDATA binary\n")
    with pytest.raises(DataError, match=r"nox\.pcd \[FIELDS\].*'x'"):
        read_pcd(tmp_path / "nox.pcd")
    (tmp_path / "size.pcd").write_bytes(b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 0\nDATA binary\n")
    with pytest.raises(DataError, match=r"size\.pcd \[SIZE\]"):
        read_pcd(tmp_path / "size.pcd")
    with pytest.raises(DataError, match=r"missing\.pcd"):
        read_pcd(tmp_path / "missing.pcd")


def test_nan_and_inf_points_are_dropped_with_a_warning(tmp_path):
    points = _cloud(50)
    points[[3, 7], 0] = np.nan
    points[11, 2] = np.inf
    PointCloud.from_xyzi_points(points).save(tmp_path / "n.pcd", encoding=Encoding.BINARY)
    with pytest.warns(UserWarning, match=r"n\.pcd: dropped 3 of 50 points"):
        back = read_pcd(tmp_path / "n.pcd")
    keep = np.ones(50, bool)
    keep[[3, 7, 11]] = False
    assert np.array_equal(back, points[keep])


def test_empty_cloud_round_trips(tmp_path):
    write_pcd(tmp_path / "e.pcd", np.zeros((0, 4), np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = read_pcd(tmp_path / "e.pcd")
    assert back.shape == (0, 4) and back.dtype == np.float32
