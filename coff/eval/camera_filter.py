"""The detections a frame scores: those in the evaluation region and, for a camera-labelled frame
(KITTI), those in the image, DontCare ones flagged.

The evaluation region (``EvalConfig.region``, :data:`coff.geometry.grid.EVAL_REGIONS`) is the
receiver's grid by default, or the paper's front crop: the GT side of it is in
:mod:`coff.eval.ground_truth`.

Detections outside the image are dropped, as SECOND and PointPillars do before a KITTI
submission; those in a DontCare region are kept but flagged, so that unmatched they count as
neither true nor false positives (the KITTI benchmark's rule).  The GT side of the same rule is in
:mod:`coff.eval.ground_truth`; the geometry in :mod:`coff.geometry.camera`.
"""
from __future__ import annotations

import numpy as np

from coff.data.types import CoopFrame, Detections
from coff.eval.records import EvalConfig
from coff.geometry.camera import boxes_in_fov, dontcare_ignored
from coff.geometry.grid import region_mask


def camera_filtered(frame: CoopFrame, detections: Detections, cfg: EvalConfig) -> tuple[Detections, np.ndarray | None]:
    """The detections in the region and the frame's field of view, and which lie in DontCare (None: no camera)."""
    if cfg.region != "grid" and len(detections):
        inside = region_mask(detections.boxes[:, :2], cfg.region)
        detections = Detections(detections.boxes[inside], detections.scores[inside])
    if frame.camera is None:
        return detections, None
    keep = boxes_in_fov(detections.boxes, frame.camera) if len(detections) else np.zeros(0, dtype=bool)
    kept = Detections(detections.boxes[keep], detections.scores[keep])
    return kept, dontcare_ignored(kept.boxes, frame.camera, cfg.iou_threshold)
