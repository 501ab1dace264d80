"""Late (box-level) fusion: every agent detects on its own map, the receiver merges the boxes."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from coff.data.types import Detections
from coff.geometry.boxes import transform_boxes
from coff.geometry.grid import BEVGrid
from coff.geometry.nms import rotated_nms
from coff.model.head import MAX_BOXES


def late_fusion(receiver_dets: Detections, sender_dets: Sequence[Detections],
                T_sender_to_receiver: Sequence[np.ndarray], grid: BEVGrid,
                nms_iou: float = 0.15, max_boxes: int | None = MAX_BOXES) -> Detections:
    """Move senders' boxes into the receiver frame, pool with the receiver's, rotated NMS, crop.

    Boxes whose centre falls outside the receiver's grid range are dropped (the receiver's
    detections are already inside it); scores are kept as each agent produced them.
    """
    if len(sender_dets) != len(T_sender_to_receiver):
        raise ValueError(f"{len(sender_dets)} sender detections but {len(T_sender_to_receiver)} transforms")
    boxes = [receiver_dets.boxes] + [transform_boxes(d.boxes, T) for d, T in zip(sender_dets, T_sender_to_receiver)]
    scores = [receiver_dets.scores] + [d.scores for d in sender_dets]
    all_boxes, all_scores = np.concatenate(boxes), np.concatenate(scores)  # (N, 7), (N,)
    inside = grid.contains(all_boxes[:, :2])
    all_boxes, all_scores = all_boxes[inside], all_scores[inside]
    keep = rotated_nms(all_boxes, all_scores, nms_iou, max_out=max_boxes)
    return Detections(all_boxes[keep], all_scores[keep])
