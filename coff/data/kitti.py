"""KITTI 3D-object reader: ``velodyne/*.bin``, ``label_2/*.txt``, ``calib/*.txt`` -> CoopFrame.

A KITTI label is ``type trunc occ alpha x1 y1 x2 y2 h w l x y z ry`` in the rectified camera frame
(x right, y down, z forward), with (x, y, z) the *bottom* centre and ``ry`` the rotation about the
camera's y axis.  The LiDAR-frame box is centre ``inv(Tr_velo_to_cam) @ inv(R0_rect) @ (x, y - h/2,
z)`` with size ``(l, w, h)`` and ``yaw = -ry - pi/2`` (wrapped): the camera's y axis points down, so
a rotation about it is the negative of one about the LiDAR's z, and ry = 0 heads along camera x =
LiDAR -y.  The frame has a single agent whose pose is the identity (world = LiDAR frame).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from coff.data.errors import DataError
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.conventions import wrap_angle
from coff.geometry.transforms import transform_points

DONT_CARE = "DontCare"


def read_velodyne(path: str | Path) -> np.ndarray:
    """``velodyne/*.bin`` (float32 x, y, z, reflectance rows) -> (N, 4) float32."""
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as err:
        raise DataError(path, None, f"cannot read velodyne file: {err}") from err
    if raw.size % 4:
        raise DataError(path, None, f"{raw.size} float32 values is not a multiple of 4 (truncated file?)")
    return raw.reshape(-1, 4)


def read_calib(path: str | Path) -> dict[str, np.ndarray]:
    """``calib/*.txt`` -> {'R0_rect': (4, 4), 'Tr_velo_to_cam': (4, 4), 'P2': (3, 4), ...}."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise DataError(path, None, f"cannot read calib file: {err}") from err
    values = {}
    for line in lines:
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        try:
            values[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError as err:
            raise DataError(path, key.strip(), f"not numbers: {err}") from err
    calib = {}
    for key, vec in values.items():
        if vec.size == 12:
            calib[key] = vec.reshape(3, 4)
    for key, size in (("R0_rect", 9), ("Tr_velo_to_cam", 12)):
        if key not in values:
            raise DataError(path, key, "missing from calib file")
        if values[key].size != size:
            raise DataError(path, key, f"expected {size} numbers, got {values[key].size}")
    r0 = np.identity(4)
    r0[:3, :3] = values["R0_rect"].reshape(3, 3)
    velo_to_cam = np.identity(4)
    velo_to_cam[:3] = values["Tr_velo_to_cam"].reshape(3, 4)
    calib["R0_rect"], calib["Tr_velo_to_cam"] = r0, velo_to_cam
    return calib


def read_labels(path: str | Path, calib: dict[str, np.ndarray],
                classes: tuple[str, ...] | None = None) -> tuple[np.ndarray, list[str]]:
    """``label_2/*.txt`` -> (N, 7) LiDAR-frame boxes and their class names (DontCare dropped)."""
    path = Path(path)
    try:
        lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except OSError as err:
        raise DataError(path, None, f"cannot read label file: {err}") from err
    kinds, rows = [], []
    for number, parts in enumerate(lines, start=1):
        if parts[0] == DONT_CARE or (classes is not None and parts[0] not in classes):
            continue
        if len(parts) < 15:
            raise DataError(path, f"line {number}", f"expected 15 fields, got {len(parts)}")
        try:
            rows.append([float(v) for v in parts[8:15]])
        except ValueError as err:
            raise DataError(path, f"line {number}", f"not numbers: {err}") from err
        kinds.append(parts[0])
    return camera_labels_to_lidar(np.array(rows, dtype=np.float64).reshape(-1, 7), calib), kinds


def camera_labels_to_lidar(labels: np.ndarray, calib: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 7) KITTI ``h w l x y z ry`` (rect camera, bottom centre) -> (N, 7) coff LiDAR boxes."""
    h, w, l = labels[:, 0], labels[:, 1], labels[:, 2]
    centre_rect = labels[:, 3:6].copy()
    centre_rect[:, 1] -= h / 2  # camera y points down: the geometric centre is h/2 above the bottom
    rect_to_velo = np.linalg.inv(calib["R0_rect"] @ calib["Tr_velo_to_cam"])
    centre_velo = transform_points(centre_rect, rect_to_velo)
    yaw = wrap_angle(-labels[:, 6] - math.pi / 2)
    return np.column_stack([centre_velo, l, w, h, yaw])


class KittiDataset:
    """Frames of a KITTI object split folder (``velodyne/``, ``calib/``, optional ``label_2/``)."""

    def __init__(self, root: str | Path, classes: tuple[str, ...] | None = ("Car", "Van", "Truck")):
        self.root, self.classes = Path(root), classes
        velodyne = self.root / "velodyne"
        if not velodyne.is_dir():
            raise DataError(velodyne, None, "KITTI velodyne folder not found")
        self.ids = sorted(p.stem for p in velodyne.glob("*.bin"))

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i: int) -> CoopFrame:
        return self.frame(self.ids[i])

    def frame(self, frame_id: str) -> CoopFrame:
        """One KITTI sample as a single-agent CoopFrame (pose = identity, GT in the LiDAR frame)."""
        return read_kitti_frame(self.root, frame_id, self.classes)


def read_kitti_frame(root: str | Path, frame_id: str, classes: tuple[str, ...] | None = None) -> CoopFrame:
    """Read ``root/{velodyne,calib,label_2}/<frame_id>`` into a CoopFrame with one agent (id 0)."""
    root = Path(root)
    points = read_velodyne(root / "velodyne" / f"{frame_id}.bin")
    label_path = root / "label_2" / f"{frame_id}.txt"
    if label_path.exists():
        calib = read_calib(root / "calib" / f"{frame_id}.txt")
        boxes, kinds = read_labels(label_path, calib, classes)
    else:  # the KITTI test split has no labels
        boxes, kinds = np.zeros((0, 7)), []
    agent = AgentObservation(cav_id=0, pose=np.identity(4), points=points)
    gt = GroundTruth(boxes=boxes, ids=np.arange(len(boxes)), kinds=[k.lower() for k in kinds])
    return CoopFrame(scenario="kitti", timestamp=frame_id, agents=[agent], gt=gt)
