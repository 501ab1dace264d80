"""KITTI reader on tiny generated files, with hand-computed boxes and a corner oracle."""
from __future__ import annotations

import math

import struct
import zlib

import numpy as np
import pytest

from coff.data.errors import DataError
from coff.data.kitti import (
    DEFAULT_IMAGE_SIZE, KittiDataset, looks_like_kitti, read_calib, read_kitti_frame, read_labels, read_png_size,
)
from coff.geometry.boxes import box_corners

# LiDAR -> camera: cam x = -velo y, cam y = -velo z, cam z = velo x, then a translation.
VELO_TO_CAM = np.array([[0, -1, 0, 0.1], [0, 0, -1, -0.2], [1, 0, 0, -0.3]], dtype=np.float64)


def _write_kitti(root, labels: list[str] | None, r0=np.identity(3), frame_id="000000", p2=None):
    for sub in ("velodyne", "label_2", "calib"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    points = np.arange(40, dtype=np.float32).reshape(10, 4)
    points.tofile(root / "velodyne" / f"{frame_id}.bin")
    other = " ".join(["7.0"] * 12)
    p2 = other if p2 is None else " ".join(map(repr, np.asarray(p2, dtype=np.float64).ravel().tolist()))
    calib = (f"P0: {other}\nP1: {other}\nP2: {p2}\nP3: {other}\nR0_rect: {' '.join(map(repr, r0.ravel().tolist()))}\n"
             f"Tr_velo_to_cam: {' '.join(map(str, VELO_TO_CAM.ravel()))}\nTr_imu_to_velo: {other}\n")
    (root / "calib" / f"{frame_id}.txt").write_text(calib)
    if labels is not None:
        (root / "label_2" / f"{frame_id}.txt").write_text("\n".join(labels) + "\n")
    return points


def _png(width: int, height: int) -> bytes:
    """A real (grey, 8-bit) PNG written from raw bytes: signature, IHDR, IDAT, IEND chunks."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    rows = b"".join(b"\x00" + bytes(width) for _ in range(height))  # filter byte 0, then the pixels
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


# A rotation close to KITTI's R0_rect and a P2 like KITTI's (focal, principal point, baseline term)
R0 = np.array([[0.9999, 0.0098, -0.0074], [-0.0099, 0.9999, -0.0043], [0.0074, 0.0044, 1.0]])
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])


def test_hand_checked_boxes(tmp_path):
    points = _write_kitti(tmp_path, [
        "Car 0.00 0 -1.5 100 100 200 200 1.50 1.60 4.00 2.00 1.80 10.00 0.00",
        "DontCare -1 -1 -10 0 0 1 1 -1 -1 -1 -1000 -1000 -1000 -10",
        "Van 0.00 0 0.0 100 100 200 200 2.00 1.80 5.00 -3.00 1.50 20.00 1.5707963267948966",
    ])
    frame = read_kitti_frame(tmp_path, "000000")
    assert np.array_equal(frame.receiver.points, points) and np.array_equal(frame.receiver.pose, np.identity(4))
    # centre_cam = (2, 1.8 - 0.75, 10) - t = (1.9, 1.25, 10.3) -> velo (10.3, -1.9, -1.25); ry = 0 heads
    # along camera +x = LiDAR -y, so yaw = -pi/2.
    np.testing.assert_allclose(frame.gt.boxes[0], [10.3, -1.9, -1.25, 4.0, 1.6, 1.5, -math.pi / 2], atol=1e-12)
    # centre_cam = (-3, 0.5, 20) - t = (-3.1, 0.7, 20.3) -> velo (20.3, 3.1, -0.7); ry = pi/2 heads along
    # camera -z = LiDAR -x, so yaw = -pi (wrapped to [-pi, pi)).
    np.testing.assert_allclose(frame.gt.boxes[1], [20.3, 3.1, -0.7, 5.0, 1.8, 2.0, -math.pi], atol=1e-12)
    assert frame.gt.kinds == ["car", "van"] and frame.gt.ids.tolist() == [0, 1]


def test_corners_match_kitti_camera_corners(tmp_path):
    """Oracle: corners built the KITTI way in the camera frame, moved to the LiDAR, equal ours."""
    h, w, l, x, y, z, ry = 1.4, 1.7, 3.9, 4.0, 1.6, 15.0, 0.7
    _write_kitti(tmp_path, [f"Car 0 0 0 0 0 1 1 {h} {w} {l} {x} {y} {z} {ry}"])
    box = read_kitti_frame(tmp_path, "000000").gt.boxes
    local = np.array([[sx * l / 2, -sy * h, sz * w / 2] for sx in (1, -1) for sy in (0, 1) for sz in (1, -1)])
    rot_y = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
    cam = local @ rot_y.T + [x, y, z]
    velo = (cam - VELO_TO_CAM[:, 3]) @ VELO_TO_CAM[:, :3]  # inverse of an orthonormal rotation + shift
    ours = box_corners(box)[0]
    assert np.abs(np.sort(ours, axis=0) - np.sort(velo, axis=0)).max() < 1e-9
    assert all(np.min(np.linalg.norm(ours - c, axis=1)) < 1e-9 for c in velo)


def test_class_filter_and_dataset(tmp_path):
    _write_kitti(tmp_path, ["Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1 10 0", "Pedestrian 0 0 0 0 0 1 1 1.7 .5 .5 1 1 5 0"])
    dataset = KittiDataset(tmp_path)
    assert len(dataset) == 1 and dataset[0].gt.kinds == ["car"]
    assert len(read_kitti_frame(tmp_path, "000000").gt.ids) == 2


def test_bad_files(tmp_path):
    _write_kitti(tmp_path, ["Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1"])
    with pytest.raises(DataError, match=r"000000\.txt \[line 1\]"):
        read_kitti_frame(tmp_path, "000000")
    (tmp_path / "calib" / "000000.txt").write_text("R0_rect: 1 0 0 0 1 0 0 0 1\n")
    (tmp_path / "label_2" / "000000.txt").write_text("Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1 10 0\n")
    with pytest.raises(DataError, match=r"\[Tr_velo_to_cam\]"):
        read_kitti_frame(tmp_path, "000000")
    np.zeros(5, np.float32).tofile(tmp_path / "velodyne" / "000000.bin")
    with pytest.raises(DataError, match=r"velodyne/000000\.bin.*multiple of 4"):
        read_kitti_frame(tmp_path, "000000")


def test_dontcare_rects_are_read(tmp_path):
    _write_kitti(tmp_path, [
        "Car 0.00 0 -1.5 100 100 200 200 1.50 1.60 4.00 2.00 1.80 10.00 0.00",
        "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10",
        "Pedestrian 0 0 0 1 2 3 4 1.7 .5 .5 1 1 5 0",
        "DontCare -1 -1 -10 0.00 185.00 12.5 210.75 -1 -1 -1 -1000 -1000 -1000 -10",
    ])
    calib = read_calib(tmp_path / "calib" / "000000.txt")
    boxes, kinds, dontcare = read_labels(tmp_path / "label_2" / "000000.txt", calib, ("Car",))
    assert kinds == ["Car"] and boxes.shape == (1, 7)
    np.testing.assert_array_equal(dontcare, [[503.89, 169.71, 590.61, 190.13], [0.0, 185.0, 12.5, 210.75]])
    labels = read_labels(tmp_path / "label_2" / "000000.txt", calib)
    assert labels.kinds == ["Car", "Pedestrian"] and labels.dontcare.shape == (2, 4)
    frame = read_kitti_frame(tmp_path, "000000", ("Car",))
    np.testing.assert_array_equal(frame.camera.dontcare, dontcare)
    (tmp_path / "label_2" / "000000.txt").write_text("Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1 10 0\n")
    assert read_kitti_frame(tmp_path, "000000").camera.dontcare.shape == (0, 4)
    (tmp_path / "label_2" / "000000.txt").write_text("DontCare -1 -1 -10 1 2\n")
    with pytest.raises(DataError, match=r"000000\.txt \[line 1\].*DontCare"):
        read_kitti_frame(tmp_path, "000000")


def test_camera_projection_is_p2_r0_tr(tmp_path):
    _write_kitti(tmp_path, ["Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1 10 0"], r0=R0, p2=P2)
    camera = read_kitti_frame(tmp_path, "000000").camera
    r0, tr = np.identity(4), np.identity(4)
    r0[:3, :3], tr[:3] = R0, VELO_TO_CAM
    np.testing.assert_allclose(camera.projection, P2 @ r0 @ tr, rtol=1e-15, atol=1e-12)
    # the same, one point step by step: LiDAR -> camera (Tr) -> rectified (R0) -> pixel (P2)
    point = np.array([12.0, -3.0, 0.5])
    cam = VELO_TO_CAM[:, :3] @ point + VELO_TO_CAM[:, 3]
    rect = R0 @ cam
    uvw = P2[:, :3] @ rect + P2[:, 3]
    np.testing.assert_allclose(camera.projection @ np.r_[point, 1.0], uvw, rtol=1e-12)
    # the label's LiDAR-frame box centre projects where P2 puts its rectified-camera centre (x, y - h/2, z)
    centre = read_kitti_frame(tmp_path, "000000").gt.boxes[0, :3]
    np.testing.assert_allclose(camera.projection @ np.r_[centre, 1.0], P2 @ [1.0, 1.0 - 0.75, 10.0, 1.0], rtol=1e-12)
    assert camera.image_size == DEFAULT_IMAGE_SIZE == (1242, 375)


def test_image_size_from_png_header(tmp_path):
    _write_kitti(tmp_path, ["Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1 10 0"])
    (tmp_path / "image_2").mkdir()
    (tmp_path / "image_2" / "000000.png").write_bytes(_png(37, 11))
    assert read_png_size(tmp_path / "image_2" / "000000.png") == (37, 11)
    assert read_kitti_frame(tmp_path, "000000").camera.image_size == (37, 11)
    (tmp_path / "image_2" / "000000.png").write_bytes(b"GIF89a" + bytes(30))
    with pytest.raises(DataError, match=r"000000\.png.*not a PNG"):
        read_kitti_frame(tmp_path, "000000")


def test_camera_without_labels_and_without_calib(tmp_path):
    _write_kitti(tmp_path, None)  # the test split: calib but no labels
    frame = read_kitti_frame(tmp_path, "000000")
    assert len(frame.gt.boxes) == 0 and frame.camera is not None and frame.camera.dontcare.shape == (0, 4)
    (tmp_path / "calib" / "000000.txt").unlink()
    assert read_kitti_frame(tmp_path, "000000").camera is None


def test_missing_p2(tmp_path):
    _write_kitti(tmp_path, ["Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1 10 0"])
    calib = tmp_path / "calib" / "000000.txt"
    calib.write_text("\n".join(line for line in calib.read_text().splitlines() if not line.startswith("P2:")))
    with pytest.raises(DataError, match=r"calib/000000\.txt \[P2\]"):
        read_kitti_frame(tmp_path, "000000")


def _two_frames(folder):
    _write_kitti(folder, ["Car 0 0 0 0 0 1 1 1.5 1.6 4 1 1 10 0"], frame_id="000007")
    _write_kitti(folder, ["Van 0 0 0 0 0 1 1 2 1.8 5 1 1 20 0", "Car 0 0 0 0 0 1 1 1.5 1.6 4 -2 1 12 0"],
                 frame_id="000003")


@pytest.mark.parametrize("split", [None, "training"])
def test_dataset_interface(tmp_path, split):
    _two_frames(tmp_path if split is None else tmp_path / split)
    dataset = KittiDataset(tmp_path, split) if split else KittiDataset(tmp_path)
    split_dir = tmp_path if split is None else tmp_path / split
    assert (dataset.root, dataset.split, dataset.split_dir) == (tmp_path, split, split_dir)
    assert dataset.scenarios() == ["kitti"]
    assert dataset.timestamps("kitti") == ["000003", "000007"]
    assert dataset.cav_ids("kitti") == [0]
    assert len(dataset) == 2
    frame = dataset.frame("kitti", "000003")
    assert (frame.scenario, frame.timestamp, frame.gt.kinds) == ("kitti", "000003", ["van", "car"])
    assert [a.cav_id for a in frame.agents] == [0] and frame.camera is not None
    assert [f.timestamp for f in dataset] == ["000003", "000007"]
    assert dataset[1].timestamp == "000007" and dataset[-1].timestamp == "000007"
    np.testing.assert_array_equal(dataset[0].gt.boxes, frame.gt.boxes)
    with pytest.raises(IndexError):
        dataset[2]
    for call in (dataset.timestamps, dataset.cav_ids, lambda s: dataset.frame(s, "000003")):
        with pytest.raises(KeyError, match="unknown scenario"):
            call("town01")
    assert looks_like_kitti(split_dir)
    assert KittiDataset(tmp_path, split, classes=("Car",))[0].gt.kinds == ["car"]


def test_dataset_errors_and_layout_detection(tmp_path):
    assert not looks_like_kitti(tmp_path)
    (tmp_path / "velodyne").mkdir()
    assert not looks_like_kitti(tmp_path)  # no .bin files
    with pytest.raises(DataError, match=r"velodyne.*velodyne folder not found"):
        KittiDataset(tmp_path / "elsewhere")
    with pytest.raises(DataError, match=r"testing.*split folder 'testing' not found"):
        KittiDataset(tmp_path, "testing")
    _two_frames(tmp_path / "training")
    (tmp_path / "training" / "velodyne" / "000003.bin").write_bytes(bytes(5))
    with pytest.raises(DataError):
        list(KittiDataset(tmp_path, "training"))
    with pytest.warns(UserWarning, match="skipped frame kitti/000003"):
        frames = list(KittiDataset(tmp_path, "training", on_error="skip"))
    assert [f.timestamp for f in frames] == ["000007"]
