"""How far each method sees: the distances of the cars it detects, and recall by distance.

The paper's "CDF vs range of detected objects": the receiver-frame distance of every counted GT
car a method detects (IoU and confidence at the config's thresholds), the maximum and 95th
percentile of those distances, and where recall over :data:`EvalConfig.range_bin_m` bins first
drops below 50 %.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from coff.eval import metrics
from coff.eval.records import EvalConfig, FrameRecord, finite, metric_frames
from coff.geometry.conventions import NEAR_FAR_SPLIT_M
from coff.geometry.grid import BEVGrid


def detected_ranges(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig) -> np.ndarray:
    """Distances from the receiver of the GT cars that ``variant`` detects (IoU, confidence 0.5)."""
    ranges = []
    for r in records:
        if variant not in r.detections or len(r.gt_boxes) == 0:
            continue
        d = r.detections[variant]
        keep = d.scores >= cfg.score_threshold
        match = metrics.match_frame(d.boxes[keep], d.scores[keep], r.gt_boxes, iou_threshold=cfg.iou_threshold,
                                    iou=cfg.iou)
        ranges.append(np.hypot(r.gt_boxes[match.gt_matched, 0], r.gt_boxes[match.gt_matched, 1]))
    return np.concatenate(ranges) if ranges else np.zeros(0)


def distance_edges(grid: BEVGrid, cfg: EvalConfig) -> np.ndarray:
    """Bin edges from 0 m to the grid's farthest corner, ``cfg.range_bin_m`` apart."""
    far = math.hypot(max(abs(grid.x_range[0]), abs(grid.x_range[1])), max(abs(grid.y_range[0]), abs(grid.y_range[1])))
    return np.arange(0.0, far + cfg.range_bin_m, cfg.range_bin_m)


def recall_by_distance(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig, edges: np.ndarray) -> dict:
    """Recall and precision per distance bin at IoU / confidence 0.5."""
    frames = metric_frames(records, variant)
    if not frames:
        return {"edges": edges.tolist(), "recall": [], "precision": [], "gt": []}
    result = metrics.by_distance(frames, edges, iou_threshold=cfg.iou_threshold,
                                 score_threshold=cfg.score_threshold, iou=cfg.iou)  # arrays per bin
    return {"edges": [float(e) for e in edges], "recall": [finite(v) for v in result["recall"]],
            "precision": [finite(v) for v in result["precision"]], "gt": [int(v) for v in result["gt"]]}


def effective_range(ranges: np.ndarray, by_dist: dict) -> dict:
    """Max and 95th-percentile detected range, and where by-distance recall first drops below 50%."""
    below = None
    for lo, recall, gt in zip(by_dist["edges"], by_dist["recall"], by_dist["gt"]):
        if gt and (recall is None or recall < 0.5):
            below = lo
            break
    return {"max_m": finite(ranges.max()) if len(ranges) else None,
            "p95_m": finite(np.percentile(ranges, 95)) if len(ranges) else None,
            "near_share": finite(np.mean(ranges < NEAR_FAR_SPLIT_M)) if len(ranges) else None,
            "recall_below_50pct_from_m": below, "detected": int(len(ranges))}


def range_summaries(records: Sequence[FrameRecord], main: Sequence[str], cfg: EvalConfig,
                    grid: BEVGrid) -> tuple[dict, dict]:
    """metrics.json ``detection_range`` and ``by_distance``, per method."""
    edges = distance_edges(grid, cfg)
    ranges, by_dist = {}, {}
    for name in main:
        by_dist[name] = recall_by_distance(records, name, cfg, edges)
        ranges[name] = effective_range(detected_ranges(records, name, cfg), by_dist[name])
    return ranges, by_dist
