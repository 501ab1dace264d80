"""AP and recall by the senders' heading relative to the receiver.

The shared BEV map is not rotation-equivariant: a warp moves a car's cells into the receiver's
grid, but their channels still describe headings and offsets in the sender's frame
(docs/benchmarks.md, "Rotation self-consistency").  Binning frames by how far their senders are
turned shows how much a fusion variant suffers from that.
"""
from __future__ import annotations

import math
from typing import Sequence

from coff.eval.records import EvalConfig, FrameRecord, evaluate_records

DEFAULT_EDGES_DEG = (0.0, 30.0, 60.0, 120.0, 150.0, 180.0)


def fold_heading_deg(yaw_deg: float) -> float:
    """|yaw| folded into [0, 180]: -170 -> 170, 350 -> 10, -180 -> 180."""
    wrapped = (float(yaw_deg) + 180.0) % 360.0 - 180.0  # [-180, 180)
    return abs(wrapped)


def frame_heading_deg(record: FrameRecord) -> float | None:
    """The largest folded |relative heading| over the frame's used senders; None without senders."""
    if not record.sender_yaw_deg:
        return None
    return max(fold_heading_deg(y) for y in record.sender_yaw_deg)


def heading_bin(heading_deg: float, edges_deg: Sequence[float]) -> int | None:
    """Index of the bin ``[lo, hi)`` holding ``heading_deg`` (the last bin also holds its upper
    edge); None outside the edges."""
    for k, (lo, hi) in enumerate(zip(edges_deg[:-1], edges_deg[1:])):
        last = k == len(edges_deg) - 2
        if lo <= heading_deg < hi or (last and heading_deg == hi):
            return k
    return None


def ap_by_relative_heading(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig,
                           edges_deg: Sequence[float] = DEFAULT_EDGES_DEG) -> list[dict]:
    """AP@``cfg.iou_threshold``, recall and frame count of ``variant`` per relative-heading bin.

    A frame's heading is the largest |yaw| of its used senders relative to the receiver
    (``FrameRecord.sender_yaw_deg``, degrees), folded into [0, 180].  Bins are ``[lo, hi)`` over
    ``edges_deg``, the last one closed (a sender at exactly 180 degrees counts).  Frames without
    senders, without detections of ``variant``, or outside the edges are left out.  AP and recall
    are ``evaluate_records(bin_records, variant, cfg)["all"]`` (all-point AP over every cached
    score, recall at ``cfg.score_threshold``); an empty bin has ``ap`` and ``recall`` None.

    Returns one dict per bin, in order:
    ``{"lo", "hi", "label", "frames", "ap", "recall", "gt"}``.
    """
    edges = [float(e) for e in edges_deg]
    if len(edges) < 2 or any(not math.isfinite(e) for e in edges) or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"edges_deg must be at least two finite, strictly increasing values, got {edges_deg}")
    members: list[list[FrameRecord]] = [[] for _ in edges[:-1]]
    for record in records:
        if variant not in record.detections:
            continue
        heading = frame_heading_deg(record)
        k = None if heading is None else heading_bin(heading, edges)
        if k is not None:
            members[k].append(record)
    out = []
    for (lo, hi), subset in zip(zip(edges[:-1], edges[1:]), members):
        block = evaluate_records(subset, variant, cfg)["all"]
        out.append({"lo": lo, "hi": hi, "label": f"{lo:g}-{hi:g}", "frames": len(subset),
                    "ap": block["ap"], "recall": block["recall"], "gt": block["gt"]})
    return out
