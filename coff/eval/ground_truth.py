"""Which ground truth counts: the rules, in one place.

* ``coff`` (default): a car whose BEV centre lies inside the receiver's grid and that has at least
  ``EvalConfig.min_points`` LiDAR points in any agent's cloud.
* ``opencood``: all eight corners inside the grid's x, y and z ranges (OpenCOOD's
  ``mask_boxes_outside_range`` on the GT), no visibility test, so cars nobody sees count and
  trucks taller than the z range never do.
* A frame with a camera (KITTI) keeps only the boxes in its field of view: its labels cover
  nothing else (the detections' side of that rule is :mod:`coff.eval.camera_filter`).
* ``EvalConfig.region`` "paper" keeps only the boxes in the paper's front crop (x in [0, 70.4] m).
* The single-vehicle target (:func:`receiver_visible`) counts only the cars the receiver itself
  sees with >= :data:`RECEIVER_MIN_POINTS` points.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from coff.data.types import CoopFrame, Detections
from coff.eval import metrics
from coff.eval.records import EvalConfig, FrameRecord
from coff.geometry.boxes import box_corners, points_in_boxes
from coff.geometry.camera import boxes_in_fov
from coff.geometry.grid import BEVGrid, region_mask
from coff.geometry.iou import bev_iou

RECEIVER_MIN_POINTS = 5  # the single-vehicle target counts cars with >= 5 points of the receiver's own


def visible_points(frame: CoopFrame) -> np.ndarray:
    """(M,) points any agent got on each GT box: the file's counts, else counted from the clouds."""
    counts = frame.gt.points_any_agent()
    if frame.gt.visibility or len(frame.gt.boxes) == 0:
        return counts
    # No visibility in the files (real OPV2V, V2V4Real, KITTI): count the points inside each box.
    per_agent = [points_in_boxes(a.points, frame.gt.in_sensor_frame(a.pose)).sum(axis=1) for a in frame.agents]
    return np.max(np.stack(per_agent), axis=0)


def corners_in_range(boxes: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """(N,) boxes whose 8 corners all lie inside the grid's x, y, z ranges (bounds included)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    corners = box_corners(boxes)  # (N, 8, 3)
    lo = np.array([grid.x_range[0], grid.y_range[0], grid.z_range[0]])
    hi = np.array([grid.x_range[1], grid.y_range[1], grid.z_range[1]])
    return np.all((corners >= lo) & (corners <= hi), axis=(1, 2))


def _counted_mask(frame: CoopFrame, grid: BEVGrid, cfg: EvalConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Receiver-frame GT boxes, which of them count, which are in range (by ``cfg.gt_rule``)."""
    boxes = frame.gt_in_receiver_frame()
    if cfg.gt_rule == "opencood":
        in_range = corners_in_range(boxes, grid)
        keep = in_range.copy()
    else:
        in_range = grid.contains(boxes[:, :2]) if len(boxes) else np.zeros(0, dtype=bool)
        keep = metrics.gt_filter(boxes, visible_points(frame), grid, min_points=cfg.min_points) if len(boxes) else in_range
    if frame.camera is not None and len(boxes):
        in_fov = boxes_in_fov(boxes, frame.camera)
        in_range, keep = in_range & in_fov, keep & in_fov
    if cfg.region != "grid" and len(boxes):
        in_region = region_mask(boxes[:, :2], cfg.region)
        in_range, keep = in_range & in_region, keep & in_region
    return boxes, keep, in_range


def counted_gt(frame: CoopFrame, grid: BEVGrid, cfg: EvalConfig) -> tuple[np.ndarray, dict[str, int]]:
    """GT boxes in the receiver frame that count (in range, >= min_points), and the counts."""
    boxes, keep, in_range = _counted_mask(frame, grid, cfg)
    dist = np.hypot(boxes[keep, 0], boxes[keep, 1])
    stats = {"in_range": int(in_range.sum()), "counted": int(keep.sum()),
             "excluded_few_points": int(in_range.sum() - keep.sum()),
             "near": int((dist < cfg.near_far_m).sum()), "far": int((dist >= cfg.near_far_m).sum())}
    return boxes[keep], stats


def receiver_points(frame: CoopFrame, grid: BEVGrid, cfg: EvalConfig) -> np.ndarray:
    """(M,) the receiver's own points on each counted GT box (the order of :func:`counted_gt`); -1 if unknown."""
    _, keep, _ = _counted_mask(frame, grid, cfg)
    own = frame.gt.visibility.get(frame.receiver.cav_id) if frame.gt.visibility else None
    return np.asarray(own)[keep].astype(np.int64) if own is not None else np.full(int(keep.sum()), -1)


def in_sender_maps(frame: CoopFrame, grid: BEVGrid, cfg: EvalConfig, senders: Sequence[int]) -> np.ndarray:
    """(M,) bool per counted GT box (the order of :func:`counted_gt`): some sender of ``senders``
    (indices into ``frame.agents``) has a point on the car and the car's centre lies inside that
    sender's own grid, so the sender's map (and its boxes) can carry it.  Uses the true poses."""
    _, keep, _ = _counted_mask(frame, grid, cfg)
    covered = np.zeros(int(keep.sum()), dtype=bool)
    if not frame.gt.visibility or not covered.size:
        return covered
    for i in senders:
        agent = frame.agents[i]
        seen = frame.gt.visibility.get(agent.cav_id)
        if seen is None:
            continue
        pose = agent.true_pose if agent.true_pose is not None else agent.pose
        centres = frame.gt.in_sensor_frame(pose)[keep]
        covered |= (np.asarray(seen)[keep] > 0) & grid.contains(centres[:, :2])
    return covered


def sender_map_coverage(records: Sequence[FrameRecord]) -> dict:
    """Of the counted cars only a sender sees (no receiver point), how many lie inside a sender's map."""
    only = covered = 0
    for r in records:
        if r.gt_receiver_points is None or r.gt_in_sender_map is None or np.any(r.gt_receiver_points < 0):
            continue
        sender_only_cars = r.gt_receiver_points == 0
        only += int(sender_only_cars.sum())
        covered += int((sender_only_cars & r.gt_in_sender_map).sum())
    return {"sender_only": only, "in_sender_map": covered, "share": covered / only if only else None}


def receiver_visible(records: Sequence[FrameRecord], min_points: int = RECEIVER_MIN_POINTS,
                     iou_threshold: float = 0.5) -> list[FrameRecord]:
    """Records whose GT is only the cars the receiver itself sees with >= ``min_points`` points.

    Detections that match (BEV IoU >= ``iou_threshold``) one of the cars left out are dropped rather
    than counted as false positives, as KITTI's "don't care" regions are.
    """
    return gt_subset(records, lambda points: points >= min_points, iou_threshold)


def sender_only(records: Sequence[FrameRecord], iou_threshold: float = 0.5) -> list[FrameRecord]:
    """Records whose GT is only the cars the receiver has no point on (what only the senders can add);
    detections of the other cars are ignored, as in :func:`receiver_visible`."""
    return gt_subset(records, lambda points: points == 0, iou_threshold)


def gt_subset(records: Sequence[FrameRecord], keep_points, iou_threshold: float = 0.5) -> list[FrameRecord]:
    """Records whose GT is the cars for which ``keep_points(receiver points per car)`` holds; detections
    matching (BEV IoU >= ``iou_threshold``) a car left out are dropped, neither TP nor FP.  Records
    without per-agent visibility are left out (the split is undefined there)."""
    out = []
    for r in records:
        if r.gt_receiver_points is None or np.any(r.gt_receiver_points < 0):
            continue
        keep = np.asarray(keep_points(r.gt_receiver_points), dtype=bool)
        left_out = r.gt_boxes[~keep]
        detections, ignored = {}, {}
        for name, d in r.detections.items():
            ignore = (bev_iou(d.boxes, left_out) >= iou_threshold).any(axis=1) if len(left_out) and len(d) \
                else np.zeros(len(d), dtype=bool)
            detections[name] = Detections(d.boxes[~ignore], d.scores[~ignore])
            if name in r.ignored:
                ignored[name] = r.ignored[name][~ignore]
        in_map = None if r.gt_in_sender_map is None else r.gt_in_sender_map[keep]
        out.append(dataclasses.replace(r, gt_boxes=r.gt_boxes[keep], gt_receiver_points=r.gt_receiver_points[keep],
                                       gt_in_sender_map=in_map, detections=detections, ignored=ignored))
    return out
