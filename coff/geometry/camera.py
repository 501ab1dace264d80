"""LiDAR boxes seen through a camera: projection, 2D rects, field of view and DontCare (pure numpy).

Used for KITTI, whose labels cover only the front camera's image (see
:class:`CameraView`).

* **Projection**: ``projection`` is the (3, 4) LiDAR -> pixel matrix (KITTI: ``P2 @ R0_rect @
  Tr_velo_to_cam``).  ``projection @ [x, y, z, 1] = (u * d, v * d, d)``: ``(u, v)`` is the pixel
  (x right, y down, origin at the top-left corner of the image) and ``d`` the *depth*, the distance
  in front of the camera along its optical axis (metres for KITTI: P2's last row is ``[0, 0, 1, t]``
  with ``t`` a few millimetres).  Only points with ``d > 0`` are in front of the camera.
* **2D rect of a box** (:func:`box_image_rects`): the axis-aligned image rect ``x1, y1, x2, y2``
  enclosing the projection of the box's visible part.  The box's 12 edges are clipped against the
  near plane ``d = NEAR_DEPTH`` first (a corner behind it is replaced by the points where its
  edges cross the plane), and the rect encloses the projections of the corners in front plus these
  crossing points.  Projecting a corner behind the camera directly would mirror it through the
  optical centre and give a rect on the wrong side of the image.  A box with no corner in front of
  the near plane has a NaN rect.  (SECOND / OpenPCDet project all 8 corners unclipped; for a box
  wholly in front of the camera, the usual KITTI case, both rules give the same rect.)
* **Field of view** (:func:`boxes_in_fov`): a box is in the camera's field of view when its centre
  has depth > 0 and its 2D rect overlaps the image: ``x1 < width``, ``y1 < height``, ``x2 > 0`` and
  ``y2 > 0`` (the test SECOND / PointPillars apply to KITTI predictions before writing them out).
* **DontCare** (:func:`dontcare_ignored`): a box is ignored when its 2D rect, clipped to the image,
  overlaps some DontCare rect by more than ``min_overlap`` of the clipped rect's own area (the
  KITTI devkit's ``boxoverlap(det, dontcare, criterion=0)`` / ``image_box_overlap(..., 0)``,
  compared with the class's overlap threshold, 0.7 for cars; continuous pixel areas, no ``+ 1``).
  A box whose clipped rect has no area (outside the image, or no corner in front) is never ignored.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coff.geometry.boxes import box_corners, check_boxes

NEAR_DEPTH = 0.1  # near clipping plane (depth units of the projection: metres for KITTI)


@dataclass
class CameraView:
    """The camera that bounds a frame's labels (KITTI): LiDAR -> pixel projection, image size, DontCare boxes.

    ``projection @ [x, y, z, 1]`` of a LiDAR-frame point is ``(u * d, v * d, d)`` with ``(u, v)`` the
    pixel and ``d`` the depth along the optical axis (see the module docstring).
    """

    # (3, 4) float64: pixel ~ projection @ [x, y, z, 1] of a LiDAR-frame point (P2 @ R0_rect @ Tr_velo_to_cam)
    projection: np.ndarray
    image_size: tuple[int, int]  # (width, height) pixels
    dontcare: np.ndarray  # (K, 4) float64 image boxes x1, y1, x2, y2 of the DontCare labels

    def __post_init__(self):
        self.projection = np.asarray(self.projection, dtype=np.float64)
        if self.projection.shape != (3, 4):
            raise ValueError(f"CameraView: projection must be 3x4, got {self.projection.shape}")
        if not np.all(np.isfinite(self.projection)):
            raise ValueError("CameraView: projection has non-finite values")
        try:
            width, height = (int(v) for v in self.image_size)
        except (TypeError, ValueError) as err:
            raise ValueError(f"CameraView: image_size must be (width, height), got {self.image_size!r}") from err
        if width <= 0 or height <= 0:
            raise ValueError(f"CameraView: image_size must be positive, got {self.image_size!r}")
        self.image_size = (width, height)
        dontcare = np.asarray(self.dontcare, dtype=np.float64)
        self.dontcare = dontcare.reshape(-1, 4) if dontcare.size == 0 else dontcare
        if self.dontcare.ndim != 2 or self.dontcare.shape[1] != 4:
            raise ValueError(f"CameraView: dontcare must be (K, 4) x1, y1, x2, y2, got {self.dontcare.shape}")


# The 12 edges of a box as corner index pairs (corner order of coff.geometry.boxes.box_corners:
# bottom face 0-3, top face 4-7, corner k + 4 above corner k).
_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]], dtype=np.int64)


def _check_projection(projection: np.ndarray) -> np.ndarray:
    projection = np.asarray(projection, dtype=np.float64)
    if projection.shape != (3, 4):
        raise ValueError(f"projection must be 3x4, got {projection.shape}")
    return projection


def project_to_image(points: np.ndarray, projection: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) LiDAR-frame points -> ((N, 2) pixels u, v; (N,) depth).

    The pixels of points with depth <= 0 (at or behind the camera) are NaN: they have no image.
    """
    projection = _check_projection(projection)
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    homogeneous = points @ projection[:, :3].T + projection[:, 3]
    depth = homogeneous[:, 2]
    in_front = depth > 0
    pixels = np.full((len(points), 2), np.nan)
    pixels[in_front] = homogeneous[in_front, :2] / depth[in_front, None]
    return pixels, depth


def box_image_rects(boxes: np.ndarray, projection: np.ndarray, near: float = NEAR_DEPTH) -> np.ndarray:
    """(N, 7) LiDAR boxes -> (N, 4) image rects x1, y1, x2, y2 of their visible part.

    The rect encloses the projected corners with depth >= ``near`` and the points where the box's
    edges cross the plane depth = ``near`` (see the module docstring); NaN where no corner is in
    front of that plane.  Not clipped to the image.
    """
    projection = _check_projection(projection)
    boxes = check_boxes(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    if near <= 0:
        raise ValueError(f"near must be > 0, got {near}")
    n = len(boxes)
    if n == 0:
        return np.zeros((0, 4))
    corners = box_corners(boxes)  # (N, 8, 3)
    depth = corners @ projection[2, :3] + projection[2, 3]  # (N, 8), affine in the point
    a, b = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]  # (N, 12, 3)
    da, db = depth[:, _EDGES[:, 0]], depth[:, _EDGES[:, 1]]  # (N, 12)
    crosses = (da >= near) != (db >= near)  # one end in front of the plane, the other behind
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, (near - da) / (db - da), 0.0)
    crossing = a + t[..., None] * (b - a)  # on the plane where ``crosses`` (depth = near exactly)
    candidates = np.concatenate([corners, crossing], axis=1).reshape(-1, 3)  # (N * 20, 3)
    valid = np.concatenate([depth >= near, crosses], axis=1)  # (N, 20)
    homogeneous = candidates @ projection[:, :3].T + projection[:, 3]
    cand_depth = np.where(valid.reshape(-1), homogeneous[:, 2], 1.0)  # >= near where valid
    pixels = (homogeneous[:, :2] / cand_depth[:, None]).reshape(n, -1, 2)
    pixels = np.where(valid[..., None], pixels, np.nan)
    rects = np.full((n, 4), np.nan)
    seen = valid.any(axis=1)
    rects[seen, :2] = np.nanmin(pixels[seen], axis=1)
    rects[seen, 2:] = np.nanmax(pixels[seen], axis=1)
    return rects


def clip_to_image(rects: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(N, 4) rects -> the same clipped to ``[0, width] x [0, height]`` (NaN stays NaN)."""
    width, height = image_size
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
    return np.clip(rects, 0.0, np.array([width, height, width, height], dtype=np.float64))


def points_in_fov(points: np.ndarray, camera: CameraView) -> np.ndarray:
    """(N,) points (LiDAR frame, >= 3 columns) that project inside the image with depth > 0."""
    pixels, depth = project_to_image(np.asarray(points)[:, :3].astype(np.float64), camera.projection)
    width, height = camera.image_size
    with np.errstate(invalid="ignore"):  # NaN pixels (behind the camera) compare False
        return (depth > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)


def boxes_in_fov(boxes: np.ndarray, camera: CameraView) -> np.ndarray:
    """(N,) bool: centre depth > 0 and 2D rect overlapping the image (see the module docstring)."""
    boxes = check_boxes(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    projection = _check_projection(camera.projection)
    width, height = camera.image_size
    centre_depth = boxes[:, :3] @ projection[2, :3] + projection[2, 3]
    rects = box_image_rects(boxes, projection)
    with np.errstate(invalid="ignore"):  # NaN rects compare False
        overlaps = (rects[:, 0] < width) & (rects[:, 1] < height) & (rects[:, 2] > 0) & (rects[:, 3] > 0)
    return (centre_depth > 0) & overlaps


def rect_overlap_fraction(rects: np.ndarray, others: np.ndarray) -> np.ndarray:
    """(N, 4), (K, 4) -> (N, K) intersection area over the area of ``rects[n]`` (KITTI criterion 0).

    0 where ``rects[n]`` has no area (or is NaN).
    """
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
    others = np.asarray(others, dtype=np.float64).reshape(-1, 4)
    iw = np.minimum(rects[:, None, 2], others[None, :, 2]) - np.maximum(rects[:, None, 0], others[None, :, 0])
    ih = np.minimum(rects[:, None, 3], others[None, :, 3]) - np.maximum(rects[:, None, 1], others[None, :, 1])
    inter = np.clip(np.nan_to_num(iw, nan=0.0), 0.0, None) * np.clip(np.nan_to_num(ih, nan=0.0), 0.0, None)
    area = np.nan_to_num((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1]), nan=0.0)
    has_area = area > 0
    out = np.zeros((len(rects), len(others)))
    out[has_area] = inter[has_area] / area[has_area, None]
    return out


def dontcare_ignored(boxes: np.ndarray, camera: CameraView, min_overlap: float) -> np.ndarray:
    """(N,) bool: the box's image rect (clipped to the image) lies more than ``min_overlap`` of its
    own area inside some DontCare rect (see the module docstring).  No DontCare -> all False."""
    boxes = check_boxes(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    dontcare = np.asarray(camera.dontcare, dtype=np.float64).reshape(-1, 4)
    if len(boxes) == 0 or len(dontcare) == 0:
        return np.zeros(len(boxes), dtype=bool)
    rects = clip_to_image(box_image_rects(boxes, camera.projection), camera.image_size)
    return np.any(rect_overlap_fraction(rects, dontcare) > min_overlap, axis=1)
