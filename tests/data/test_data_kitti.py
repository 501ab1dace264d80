"""KITTI reader on tiny generated files, with hand-computed boxes and a corner oracle."""
from __future__ import annotations

import math

import numpy as np
import pytest

from coff.data.errors import DataError
from coff.data.kitti import KittiDataset, read_kitti_frame
from coff.geometry.boxes import box_corners

# LiDAR -> camera: cam x = -velo y, cam y = -velo z, cam z = velo x, then a translation.
VELO_TO_CAM = np.array([[0, -1, 0, 0.1], [0, 0, -1, -0.2], [1, 0, 0, -0.3]], dtype=np.float64)


def _write_kitti(root, labels: list[str], r0=np.identity(3), frame_id="000000"):
    for sub in ("velodyne", "label_2", "calib"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    points = np.arange(40, dtype=np.float32).reshape(10, 4)
    points.tofile(root / "velodyne" / f"{frame_id}.bin")
    p2 = " ".join(["7.0"] * 12)
    calib = (f"P0: {p2}\nP1: {p2}\nP2: {p2}\nP3: {p2}\nR0_rect: {' '.join(map(str, r0.ravel()))}\n"
             f"Tr_velo_to_cam: {' '.join(map(str, VELO_TO_CAM.ravel()))}\nTr_imu_to_velo: {p2}\n")
    (root / "calib" / f"{frame_id}.txt").write_text(calib)
    (root / "label_2" / f"{frame_id}.txt").write_text("\n".join(labels) + "\n")
    return points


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
