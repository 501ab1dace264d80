"""The frames drawn in the report: BEV panels and feature heatmaps of one frame per scenario kind."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from coff.data.types import CoopFrame, Detections
from coff.eval.encoding import EncodedFrame
from coff.eval.records import FrameRecord, Showcase
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import build_fusion
from coff.geometry.boxes import transform_boxes


def _channel_max(m: torch.Tensor) -> np.ndarray:
    return m.detach().amax(dim=0).float().cpu().numpy()


def showcase(detector, frame: CoopFrame, senders: Sequence[int], encoded: EncodedFrame, record: FrameRecord,
             fusion_cfg: FusionConfig, score_threshold: float) -> Showcase:
    """The frame's detections, the first sender's own boxes and the maps before and after fusion."""
    warped, masks = encoded.warp(detector.cfg.grid)  # (K, C, H, W), (K, H, W)
    with torch.no_grad():
        fcooper = build_fusion("fcooper", fusion_cfg).fuse(encoded.maps[0], list(warped), list(masks))
        coff = build_fusion("coff", fusion_cfg).fuse(encoded.maps[0], list(warped), list(masks))
    heatmaps = {"receiver": _channel_max(encoded.maps[0]), "warped sender 1": _channel_max(warped[0]),
                "F-Cooper fused": _channel_max(fcooper), "CoFF fused": _channel_max(coff)}
    first = encoded.agents_detected(score_threshold)[1]
    sender_only = Detections(transform_boxes(first.boxes, encoded.transforms[0]), first.scores)
    return Showcase(frame, record.kind, list(senders), dict(record.detections), sender_only, record.gt_boxes,
                    heatmaps, masks.any(dim=0).cpu().numpy())
