"""The inference pipeline: choose senders, encode, warp, fuse, detect — for all six methods.

    ego         the receiver's own map
    late        every agent detects alone; boxes moved to the receiver and merged by rotated NMS
    early       (Cooper) senders' points moved to the receiver frame, one encode of the union
    fcooper     element-wise max of the receiver map and the warped sender maps
    coff_noenh  CoFF with Y = 1 (sender enhancement X only)
    coff        CoFF, F = {F3 ∪ max(F1, F2·X)}·Y

Sender selection: senders farther than ``cfg.comm_range_m`` are dropped, then only the
``cfg.max_senders`` nearest (xy distance between LiDAR positions) are kept; the kept senders keep
their order in the frame, so diagnostics line up with ``frame.senders`` when nothing is dropped.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from coff.data.types import AgentObservation, CoopFrame, Detections
from coff.fusion.base import FeatureFusion, FusionInfo
from coff.fusion.coff import CoFFFusion
from coff.fusion.config import FusionConfig
from coff.fusion.early import merge_points
from coff.fusion.ego import EgoFusion
from coff.fusion.late import late_fusion
from coff.fusion.maxout import FCooperFusion
from coff.fusion.warp import warp_batch
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import sender_to_receiver
from coff.model.detector import load_detector

METHODS = ("ego", "late", "early", "fcooper", "coff_noenh", "coff")
MAP_METHODS = ("ego", "fcooper", "coff_noenh", "coff")  # fuse already-encoded maps
TRAINABLE_METHODS = ("ego", "early", "fcooper", "coff_noenh", "coff")  # produce one fused map


def check_method(method: str, allowed: Sequence[str] = METHODS) -> None:
    if method not in allowed:
        raise ValueError(f"unknown or unsupported fusion method {method!r} here; choose from {tuple(allowed)}")


def build_fusion(method: str, cfg: FusionConfig) -> FeatureFusion:
    """The feature-level strategy object for ``method`` (one of MAP_METHODS)."""
    check_method(method, MAP_METHODS)
    if method == "ego":
        return EgoFusion()
    if method == "fcooper":
        return FCooperFusion()
    return CoFFFusion(cfg, enhance=(method == "coff"))


def select_senders(frame: CoopFrame, cfg: FusionConfig) -> list[AgentObservation]:
    """Senders within ``comm_range_m`` and among the ``max_senders`` nearest, in frame order."""
    receiver_xy = frame.receiver.pose[:2, 3]
    distances = np.array([np.linalg.norm(s.pose[:2, 3] - receiver_xy) for s in frame.senders])
    candidates = np.arange(len(frame.senders))
    if cfg.comm_range_m is not None:
        candidates = candidates[distances <= cfg.comm_range_m]
    nearest = candidates[np.argsort(distances[candidates], kind="stable")][:cfg.max_senders]
    return [frame.senders[k] for k in sorted(nearest)]


def sender_transforms(receiver: AgentObservation, senders: Sequence[AgentObservation]) -> list[np.ndarray]:
    """4x4 sender->receiver transforms from the agents' (possibly noisy) poses."""
    return [sender_to_receiver(s.pose, receiver.pose) for s in senders]


def fuse_maps(receiver_map: Tensor, sender_maps: Sequence[Tensor], T_s2r: Sequence[np.ndarray], grid: BEVGrid,
              method: str, cfg: FusionConfig) -> tuple[Tensor, list[FusionInfo]]:
    """Warp already-encoded sender maps (C, H, W) into the receiver grid and fuse -> ((C, H, W), infos).

    This is what a V2V receiver node calls with the maps that arrived over the network.
    """
    strategy = build_fusion(method, cfg)
    if len(sender_maps) != len(T_s2r):
        raise ValueError(f"{len(sender_maps)} sender maps but {len(T_s2r)} transforms")
    if method == "ego" or not sender_maps:
        return strategy.fuse_with_info(receiver_map, [], [])
    warped, masks = warp_batch(torch.stack(list(sender_maps)), T_s2r, grid)  # (K, C, H, W), (K, H, W)
    return strategy.fuse_with_info(receiver_map, list(warped), list(masks))


def _device_of(detector: torch.nn.Module) -> torch.device:
    return next(detector.parameters()).device


def _points_tensors(agents: Sequence[AgentObservation], device) -> list[Tensor]:
    return [torch.from_numpy(np.ascontiguousarray(a.points, dtype=np.float32)).to(device) for a in agents]


def fuse_frame_with_info(detector, frame: CoopFrame, method: str,
                         cfg: FusionConfig) -> tuple[Tensor, list[FusionInfo]]:
    """The fused (C, H, W) map of one frame and per-sender diagnostics; differentiable."""
    check_method(method, TRAINABLE_METHODS)
    device = _device_of(detector)
    receiver = frame.receiver
    senders = [] if method == "ego" else select_senders(frame, cfg)
    transforms = sender_transforms(receiver, senders)
    if method == "early":
        merged = merge_points(receiver.points, [s.points for s in senders], transforms)
        return detector.encode(torch.from_numpy(merged).to(device)), []  # (C, H, W)
    maps = detector.encode_batch(_points_tensors([receiver] + senders, device))  # (1 + K, C, H, W)
    return fuse_maps(maps[0], list(maps[1:]), transforms, detector.cfg.grid, method, cfg)


def fuse_frame(detector, frame: CoopFrame, method: str, cfg: FusionConfig) -> Tensor:
    """The fused (C, H, W) map of one frame for 'ego', 'early', 'fcooper', 'coff_noenh', 'coff'."""
    return fuse_frame_with_info(detector, frame, method, cfg)[0]


def _decode(detector, maps: Tensor, cfg: FusionConfig, score_threshold: float) -> list[Detections]:
    return detector.decode(detector.head(maps), score_threshold=score_threshold,
                           nms_iou=cfg.nms_iou, max_boxes=cfg.max_boxes)


@torch.no_grad()
def detect_frame_with_info(detector, frame: CoopFrame, method: str, cfg: FusionConfig,
                           score_threshold: float = 0.1) -> tuple[Detections, list[FusionInfo]]:
    """Detections in the receiver frame and the fusion diagnostics (empty for ego/early/late)."""
    check_method(method)
    if method != "late":
        fused, infos = fuse_frame_with_info(detector, frame, method, cfg)
        return _decode(detector, fused[None], cfg, score_threshold)[0], infos
    receiver, senders = frame.receiver, select_senders(frame, cfg)
    maps = detector.encode_batch(_points_tensors([receiver] + senders, _device_of(detector)))  # (1 + K, C, H, W)
    per_agent = _decode(detector, maps, cfg, score_threshold)  # each in its own sensor frame
    merged = late_fusion(per_agent[0], per_agent[1:], sender_transforms(receiver, senders),
                         detector.cfg.grid, nms_iou=cfg.nms_iou, max_boxes=cfg.max_boxes)
    return merged, []


def detect_frame(detector, frame: CoopFrame, method: str, cfg: FusionConfig,
                 score_threshold: float = 0.1) -> Detections:
    """Detections of one frame in the receiver frame, for any of the six METHODS (no grad)."""
    return detect_frame_with_info(detector, frame, method, cfg, score_threshold)[0]


class CooperativeInference:
    """A detector, a FusionConfig and a device held together: ``infer(frame, "coff") -> Detections``."""

    def __init__(self, detector, cfg: FusionConfig | None = None, device: str | torch.device | None = None,
                 score_threshold: float = 0.1):
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.detector = detector.to(self.device).eval()
        self.cfg = cfg or FusionConfig()
        self.score_threshold = score_threshold

    @classmethod
    def from_weights(cls, weights: str = "default", cfg: FusionConfig | None = None,
                     device: str | None = None, score_threshold: float = 0.1) -> "CooperativeInference":
        """Load ``coff.model.detector.load_detector(weights)`` and wrap it."""
        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        return cls(load_detector(weights, device=device), cfg, device, score_threshold)

    def __call__(self, frame: CoopFrame, method: str = "coff") -> Detections:
        return detect_frame(self.detector, frame, method, self.cfg, self.score_threshold)

    def with_info(self, frame: CoopFrame, method: str = "coff") -> tuple[Detections, list[FusionInfo]]:
        """Detections and the per-sender FusionInfo (S, X, A_o/A) of one frame."""
        return detect_frame_with_info(self.detector, frame, method, self.cfg, self.score_threshold)
