"""KITTI 3D-object reader: ``velodyne/*.bin``, ``label_2/*.txt``, ``calib/*.txt`` -> CoopFrame.

A KITTI label is ``type trunc occ alpha x1 y1 x2 y2 h w l x y z ry`` in the rectified camera frame
(x right, y down, z forward), with (x, y, z) the *bottom* centre and ``ry`` the rotation about the
camera's y axis.  The LiDAR-frame box is centre ``inv(Tr_velo_to_cam) @ inv(R0_rect) @ (x, y - h/2,
z)`` with size ``(l, w, h)`` and ``yaw = -ry - pi/2`` (wrapped): the camera's y axis points down, so
a rotation about it is the negative of one about the LiDAR's z, and ry = 0 heads along camera x =
LiDAR -y.  The frame has a single agent whose pose is the identity (world = LiDAR frame).

The labels only cover the front camera's image, so a frame whose calib file exists carries
``camera`` (:class:`coff.geometry.camera.CameraView`): the LiDAR -> pixel matrix ``P2 @ R0_rect @
Tr_velo_to_cam`` (3 x 4), the image size and the 2D rects (label fields 4..7, ``x1 y1 x2 y2``) of
the ``DontCare`` labels, regions where the benchmark ignores detections (see
:mod:`coff.geometry.camera`).  The image size is read from the header of ``image_2/<id>.png``
when that file exists (no image decoding), else it is KITTI's usual 1242 x 375 (the image sizes
of KITTI object vary slightly, about 1224..1242 x 370..376, so give the images where it matters).

Layout: ``ROOT/training/{velodyne,calib,label_2,image_2}/<id>.*`` and ``ROOT/testing/...``
(no ``label_2``); :class:`KittiDataset` reads one such split folder.
"""
from __future__ import annotations

import math
import struct
import warnings
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from coff.data.errors import DataError
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.boxes import box_corners
from coff.geometry.camera import CameraView
from coff.geometry.conventions import wrap_angle
from coff.geometry.transforms import transform_points

DONT_CARE = "DontCare"
SCENARIO = "kitti"  # the one scenario name of a KITTI dataset
DEFAULT_IMAGE_SIZE = (1242, 375)  # (width, height) of most KITTI object images, used without image_2/<id>.png
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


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


class KittiLabels(NamedTuple):
    """What :func:`read_labels` returns (unpacks as ``boxes, kinds, dontcare``)."""

    boxes: np.ndarray  # (N, 7) LiDAR-frame boxes of the kept classes
    kinds: list[str]  # (N,) their KITTI class names (as in the file: "Car", "Van", ...)
    dontcare: np.ndarray  # (K, 4) float64 image rects x1, y1, x2, y2 of the DontCare labels


def read_labels(path: str | Path, calib: dict[str, np.ndarray],
                classes: tuple[str, ...] | None = None) -> KittiLabels:
    """``label_2/*.txt`` -> LiDAR-frame boxes and class names (DontCare and other classes dropped),
    and the DontCare 2D rects (fields 4..7; kept whatever ``classes`` is)."""
    path = Path(path)
    try:
        lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except OSError as err:
        raise DataError(path, None, f"cannot read label file: {err}") from err
    kinds, rows, dontcare = [], [], []
    for number, parts in enumerate(lines, start=1):
        if parts[0] == DONT_CARE:
            if len(parts) < 8:
                raise DataError(path, f"line {number}",
                                f"DontCare needs the 2D box (fields 4..7), got {len(parts)} fields")
            try:
                dontcare.append([float(v) for v in parts[4:8]])
            except ValueError as err:
                raise DataError(path, f"line {number}", f"not numbers: {err}") from err
            continue
        if classes is not None and parts[0] not in classes:
            continue
        if len(parts) < 15:
            raise DataError(path, f"line {number}", f"expected 15 fields, got {len(parts)}")
        try:
            rows.append([float(v) for v in parts[8:15]])
        except ValueError as err:
            raise DataError(path, f"line {number}", f"not numbers: {err}") from err
        kinds.append(parts[0])
    boxes = camera_labels_to_lidar(np.array(rows, dtype=np.float64).reshape(-1, 7), calib)
    return KittiLabels(boxes, kinds, np.array(dontcare, dtype=np.float64).reshape(-1, 4))


def lidar_to_image(calib: dict[str, np.ndarray], path: str | Path = "calib") -> np.ndarray:
    """(3, 4) LiDAR -> left colour camera pixel matrix ``P2 @ R0_rect @ Tr_velo_to_cam``.

    ``path`` only names the calib file in the :class:`DataError` raised when it has no ``P2``.
    """
    if "P2" not in calib:
        raise DataError(path, "P2", "missing from calib file (needed for the camera's field of view)")
    return calib["P2"] @ calib["R0_rect"] @ calib["Tr_velo_to_cam"]


def read_png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR chunk (bytes 16..24, big-endian), without decoding it."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as err:
        raise DataError(path, None, f"cannot read image: {err}") from err
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise DataError(path, None, "not a PNG file (no PNG signature / IHDR header)")
    width, height = struct.unpack(">II", head[16:24])
    if width == 0 or height == 0:
        raise DataError(path, "IHDR", f"image size {width} x {height}")
    return int(width), int(height)


def image_size(root: str | Path, frame_id: str) -> tuple[int, int]:
    """(width, height) of ``root/image_2/<frame_id>.png`` when it exists, else :data:`DEFAULT_IMAGE_SIZE`."""
    path = Path(root) / "image_2" / f"{frame_id}.png"
    return read_png_size(path) if path.exists() else DEFAULT_IMAGE_SIZE


def camera_labels_to_lidar(labels: np.ndarray, calib: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 7) KITTI ``h w l x y z ry`` (rect camera, bottom centre) -> (N, 7) coff LiDAR boxes."""
    h, w, l = labels[:, 0], labels[:, 1], labels[:, 2]
    centre_rect = labels[:, 3:6].copy()
    centre_rect[:, 1] -= h / 2  # camera y points down: the geometric centre is h/2 above the bottom
    rect_to_velo = np.linalg.inv(calib["R0_rect"] @ calib["Tr_velo_to_cam"])
    centre_velo = transform_points(centre_rect, rect_to_velo)
    yaw = wrap_angle(-labels[:, 6] - math.pi / 2)
    return np.column_stack([centre_velo, l, w, h, yaw])


def looks_like_kitti(folder: str | Path) -> bool:
    """True when ``folder`` has a ``velodyne/`` folder holding ``.bin`` files (a KITTI split folder)."""
    velodyne = Path(folder) / "velodyne"
    return velodyne.is_dir() and any(velodyne.glob("*.bin"))


class KittiDataset:
    """Frames of a KITTI object split folder, with the interface of :class:`coff.data.opv2v.OPV2VDataset`.

    ``split`` given: reads ``root/<split>/`` (KITTI's ``training`` / ``testing``); else ``root``
    itself is the split folder (``velodyne/``, ``calib/``, optional ``label_2/`` and ``image_2/``).
    The dataset is one scenario, ``"kitti"``, whose timestamps are the frame ids (sorted) and whose
    only agent is cav 0.  ``on_error="skip"`` makes iteration skip unreadable frames (warning),
    ``"raise"`` raises :class:`DataError`.
    """

    def __init__(self, root: str | Path, split: str | None = None,
                 classes: tuple[str, ...] | None = ("Car", "Van", "Truck"), on_error: str = "raise"):
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        self.root, self.split, self.classes, self.on_error = Path(root), split, classes, on_error
        self.split_dir = self.root if split is None else self.root / split
        if split is not None and not self.split_dir.is_dir():
            raise DataError(self.split_dir, None, f"split folder {split!r} not found under {self.root}")
        velodyne = self.split_dir / "velodyne"
        if not velodyne.is_dir():
            raise DataError(velodyne, None, "KITTI velodyne folder not found")
        self.ids = sorted(p.stem for p in velodyne.glob("*.bin"))

    def scenarios(self) -> list[str]:
        """``["kitti"]``: the whole split is one scenario."""
        return [SCENARIO]

    def _check_scenario(self, scenario: str) -> None:
        if scenario != SCENARIO:
            raise KeyError(f"unknown scenario {scenario!r}; have {self.scenarios()}")

    def timestamps(self, scenario: str) -> list[str]:
        """The frame ids (``velodyne/*.bin`` stems), sorted."""
        self._check_scenario(scenario)
        return list(self.ids)

    def cav_ids(self, scenario: str) -> list[int]:
        """``[0]``: a KITTI frame has one agent."""
        self._check_scenario(scenario)
        return [0]

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i: int) -> CoopFrame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame index {i} out of range for {len(self)} frames")
        return self.frame(SCENARIO, self.ids[i])

    def __iter__(self) -> Iterator[CoopFrame]:
        for frame_id in self.ids:
            try:
                yield self.frame(SCENARIO, frame_id)
            except DataError as err:
                if self.on_error == "raise":
                    raise
                warnings.warn(f"skipped frame {SCENARIO}/{frame_id}: {err}", stacklevel=2)

    def frame(self, scenario: str, timestamp: str) -> CoopFrame:
        """One KITTI sample as a single-agent CoopFrame (pose = identity, GT in the LiDAR frame)."""
        self._check_scenario(scenario)
        return read_kitti_frame(self.split_dir, timestamp, self.classes)


def read_kitti_frame(root: str | Path, frame_id: str, classes: tuple[str, ...] | None = None) -> CoopFrame:
    """Read ``root/{velodyne,calib,label_2,image_2}/<frame_id>`` into a CoopFrame with one agent (id 0).

    The calib file is required when the label file exists; ``camera`` is set whenever the calib
    file exists (with no DontCare rects when there is no label file, as in the test split).
    """
    root = Path(root)
    points = read_velodyne(root / "velodyne" / f"{frame_id}.bin")
    label_path = root / "label_2" / f"{frame_id}.txt"
    calib_path = root / "calib" / f"{frame_id}.txt"
    boxes, kinds, dontcare = np.zeros((0, 7)), [], np.zeros((0, 4))
    camera = None
    if label_path.exists() or calib_path.exists():
        calib = read_calib(calib_path)
        if label_path.exists():
            boxes, kinds, dontcare = read_labels(label_path, calib, classes)
        # else: the KITTI test split has no labels
        camera = CameraView(lidar_to_image(calib, calib_path), image_size(root, frame_id), dontcare)
    agent = AgentObservation(cav_id=0, pose=np.identity(4), points=points)
    gt = GroundTruth(boxes=boxes, ids=np.arange(len(boxes)), kinds=[k.lower() for k in kinds])
    return CoopFrame(scenario=SCENARIO, timestamp=frame_id, agents=[agent], gt=gt, camera=camera)


# KITTI's calibration with the axes made exact: P2 of the 2011_09_26 drives, and the LiDAR 0.27 m
# behind and 0.08 m above the camera (cam x = -velo y, cam y = -velo z, cam z = velo x).
KITTI_P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791],
                     [0.0, 0.0, 1.0, 0.002745884]])
KITTI_VELO_TO_CAM = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])


def _matrix_row(m: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(m, dtype=np.float64).ravel())


def _image_rect(corners: np.ndarray, projection: np.ndarray, size: tuple[int, int]) -> np.ndarray | None:
    """The image rect x1 y1 x2 y2 of LiDAR-frame box corners (8, 3), or None when behind or outside."""
    uvd = np.column_stack([corners, np.ones(len(corners))]) @ projection.T
    if np.any(uvd[:, 2] < 0.5):
        return None
    uv = uvd[:, :2] / uvd[:, 2:]
    x1, y1 = np.clip(uv.min(0), 0, size)
    x2, y2 = np.clip(uv.max(0), 0, size)
    return None if x2 - x1 < 1 or y2 - y1 < 1 else np.array([x1, y1, x2, y2])


def write_kitti_sample(split_dir: str | Path, frame: CoopFrame, frame_id: str, min_points: int = 1) -> None:
    """The receiver of ``frame`` as one KITTI object sample (velodyne, calib, label_2) in ``split_dir``.

    Labels are what KITTI's annotators could label: vehicles in the camera image with at least
    ``min_points`` receiver points; an unseen vehicle in the image becomes a ``DontCare`` rect, so a
    detection on it is neither right nor wrong.  Points are written as they are (full 360 degrees).
    """
    base = Path(split_dir)
    for sub in ("velodyne", "calib", "label_2"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    frame.receiver.points.astype(np.float32).tofile(base / "velodyne" / f"{frame_id}.bin")
    identity = _matrix_row(np.identity(3))
    p2, tr = _matrix_row(KITTI_P2), _matrix_row(KITTI_VELO_TO_CAM)
    (base / "calib" / f"{frame_id}.txt").write_text(f"P0: {p2}\nP1: {p2}\nP2: {p2}\nP3: {p2}\nR0_rect: {identity}\n"
                                                    f"Tr_velo_to_cam: {tr}\nTr_imu_to_velo: {tr}\n")
    projection = KITTI_P2 @ np.vstack([KITTI_VELO_TO_CAM, [0, 0, 0, 1]])
    boxes = frame.gt_in_receiver_frame()
    seen = frame.gt.visibility.get(frame.receiver.cav_id, np.full(len(boxes), min_points))
    kinds = frame.gt.kinds or ["car"] * len(boxes)
    lines = []
    for box, points, kind, corners in zip(boxes, seen, kinds, box_corners(boxes)):
        rect = _image_rect(corners, projection, DEFAULT_IMAGE_SIZE)
        if rect is None:
            continue
        if points < min_points:
            lines.append(f"{DONT_CARE} -1 -1 -10 {rect[0]:.2f} {rect[1]:.2f} {rect[2]:.2f} {rect[3]:.2f} "
                         "-1 -1 -1 -1000 -1000 -1000 -10")
            continue
        x, y, z, l, w, h, yaw = box
        cam = KITTI_VELO_TO_CAM[:, :3] @ [x, y, z] + KITTI_VELO_TO_CAM[:, 3]
        ry = float(wrap_angle(-yaw - math.pi / 2))
        lines.append(f"{kind.capitalize()} 0.00 0 0.00 {rect[0]:.2f} {rect[1]:.2f} {rect[2]:.2f} {rect[3]:.2f} "
                     f"{h:.6f} {w:.6f} {l:.6f} {cam[0]:.6f} {cam[1] + h / 2:.6f} {cam[2]:.6f} {ry:.6f}")
    (base / "label_2" / f"{frame_id}.txt").write_text("".join(line + "\n" for line in lines))
