"""The inference pipeline: choose senders, encode, warp, fuse, detect — for all six methods.

    ego         the receiver's own map
    late        every agent detects alone; boxes moved to the receiver and merged by rotated NMS
    early       (Cooper) senders' points moved to the receiver frame, one encode of the union
    fcooper     element-wise max of the receiver map and the warped sender maps
    coff_noenh  CoFF with Y = 1 (sender enhancement X only)
    coff        CoFF, F = {F3 ∪ max(F1, F2·X)}·Y
    attfuse     OPV2V's attentive fusion: per-cell attention, the receiver's cell as the query
    provmax     F-Cooper's max plus a learned per-cell correction that sees each agent's vector (not the paper's)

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
from coff.fusion.attfuse import AttFuseFusion
from coff.fusion.base import FeatureFusion, FusionInfo
from coff.fusion.coff import CoFFFusion
from coff.fusion.config import FusionConfig
from coff.fusion.early import merge_points
from coff.fusion.ego import EgoFusion
from coff.fusion.late import late_fusion
from coff.fusion.maxout import FCooperFusion
from coff.fusion.provenance import ProvenanceFusion
from coff.fusion.warp import coverage_masks, warp_batch
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import sender_to_receiver, transform_points
from coff.model.device import resolve_device
from coff.model.detector import load_detector

METHODS = ("ego", "late", "early", "fcooper", "coff_noenh", "coff", "attfuse")
# Fusions with learned parts of their own, beyond the paper's and its baselines: `coff eval` runs them
# when their weights are found (a weights file named as the method), `coff detect` and `coff train` always.
OPTIONAL_METHODS = ("provmax",)
MAP_METHODS = ("ego", "fcooper", "coff_noenh", "coff", "attfuse", "provmax")  # fuse already-encoded maps
TRAINABLE_METHODS = ("ego", "early", "fcooper", "coff_noenh", "coff", "attfuse", "provmax")  # one fused map


# Each method's shipped weights (coff/weights/<name>; docs/training.md), trained with that fusion in the loop
# on the 360-degree grid; the feature methods carry the wire codec (a 1x1 128 -> 32 -> 128 code of every
# sent map), so one file per method is what a vehicle runs.  Late fusion runs the ego detector on every
# agent.  The per-method protocol feeds them the senders' whole maps (through the codec), the broadcast
# protocol the V2V nodes' message.
METHOD_WEIGHTS = {"ego": "ego", "late": "ego", "early": "early", "fcooper": "fcooper",
                  "coff_noenh": "coff_noenh", "coff": "coff", "attfuse": "attfuse", "provmax": "provmax"}
BROADCAST_METHOD_WEIGHTS = METHOD_WEIGHTS


def trained_alignment(weights) -> str:
    """The sender alignment the weights were trained with ("features" when their config does not say)."""
    from coff.model.detector import trained_fusion

    return str(trained_fusion(weights).get("align", "features"))


def check_method(method: str, allowed: Sequence[str] = METHODS + OPTIONAL_METHODS) -> None:
    if method not in allowed:
        raise ValueError(f"unknown or unsupported fusion method {method!r} here; choose from {tuple(allowed)}")


def build_fusion(method: str, cfg: FusionConfig, detector=None) -> FeatureFusion:
    """The feature-level strategy object for ``method`` (one of MAP_METHODS).

    ``detector``: the network whose learned fusion part provmax runs (its ``provenance`` module);
    the other strategies have no weights and ignore it.
    """
    check_method(method, MAP_METHODS)
    if method == "ego":
        return EgoFusion()
    if method == "fcooper":
        return FCooperFusion()
    if method == "attfuse":
        return AttFuseFusion()
    if method == "provmax":
        return ProvenanceFusion(getattr(detector, "provenance", None))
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
              method: str, cfg: FusionConfig, detector=None) -> tuple[Tensor, list[FusionInfo]]:
    """Bring sender maps (C, H, W) into the receiver grid and fuse -> ((C, H, W), infos).

    With ``cfg.align == "features"`` the maps are in each sender's own frame and are warped; with
    "points" they were encoded from aligned points (:func:`aligned_sender_points`) and only the
    overlap masks come from ``T_s2r``.  ``detector`` carries provmax's learned part (:func:`build_fusion`).
    """
    strategy = build_fusion(method, cfg, detector)
    if len(sender_maps) != len(T_s2r):
        raise ValueError(f"{len(sender_maps)} sender maps but {len(T_s2r)} transforms")
    if method == "ego" or not sender_maps:
        return strategy.fuse_with_info(receiver_map, [], [])
    warped, masks = receiver_grid_views(list(sender_maps), T_s2r, grid, cfg)
    return strategy.fuse_with_info(receiver_map, list(warped), list(masks))


def receiver_grid_views(sender_maps: Tensor | Sequence[Tensor], T_s2r: Sequence[np.ndarray], grid: BEVGrid,
                        cfg: FusionConfig) -> tuple[Tensor, Tensor]:
    """(K, C, H, W) sender maps, or K (C, H, W) maps -> (maps in the receiver grid, zero outside the
    overlap; (K, H, W) masks)."""
    if cfg.align == "points":
        sender_maps = sender_maps if isinstance(sender_maps, Tensor) else torch.stack(list(sender_maps))
        masks = torch.from_numpy(coverage_masks(T_s2r, grid)).to(sender_maps.device)  # (K, H, W)
        return sender_maps * masks[:, None].to(sender_maps.dtype), masks
    return warp_batch(sender_maps, T_s2r, grid, cfg.resample)


def aligned_sender_points(points: np.ndarray, T_sender_to_receiver: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """``align: points``: the sender's points inside its own grid range, moved into the receiver frame.

    The crop keeps what the sender covers the same under both alignments (its own range), so the
    two differ only in where the encoder runs.
    """
    own = points[grid.contains(points[:, :2])]
    return transform_points(own, T_sender_to_receiver)


def sender_clouds(senders: Sequence[AgentObservation], transforms: Sequence[np.ndarray], grid: BEVGrid,
                  cfg: FusionConfig) -> list[np.ndarray]:
    """The clouds the senders encode: their own (``align: features``) or aligned (``align: points``)."""
    if cfg.align == "points":
        return [aligned_sender_points(s.points, T, grid) for s, T in zip(senders, transforms)]
    return [s.points for s in senders]


def _device_of(detector: torch.nn.Module) -> torch.device:
    return next(detector.parameters()).device


def points_tensors(clouds: Sequence[np.ndarray], device) -> list[Tensor]:
    """(N, 4) float32 clouds as tensors on ``device``, as the encoder takes them."""
    return [torch.from_numpy(np.ascontiguousarray(c, dtype=np.float32)).to(device) for c in clouds]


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
    clouds = [receiver.points] + sender_clouds(senders, transforms, detector.cfg.grid, cfg)
    maps = detector.encode_batch(points_tensors(clouds, device))  # (1 + K, C, H, W)
    received = detector.over_the_wire(maps[1:]) if senders else maps[1:]  # the codec's round trip, if any
    return fuse_maps(maps[0], list(received), transforms, detector.cfg.grid, method, cfg, detector)


def fuse_frame(detector, frame: CoopFrame, method: str, cfg: FusionConfig) -> Tensor:
    """The fused (C, H, W) map of one frame for any of TRAINABLE_METHODS."""
    return fuse_frame_with_info(detector, frame, method, cfg)[0]


def decode_heads(detector, out, cfg: FusionConfig, score_threshold: float) -> list[Detections]:
    """Head maps -> boxes with the config's decode constants (NMS IoU and the two caps): every decode goes here."""
    return detector.decode(out, score_threshold=score_threshold, nms_iou=cfg.nms_iou, max_boxes=cfg.max_boxes,
                           pre_nms=cfg.pre_nms)


def _decode(detector, maps: Tensor, cfg: FusionConfig, score_threshold: float) -> list[Detections]:
    return decode_heads(detector, detector.head(maps), cfg, score_threshold)


@torch.no_grad()
def detect_frame_with_info(detector, frame: CoopFrame, method: str, cfg: FusionConfig,
                           score_threshold: float = 0.1) -> tuple[Detections, list[FusionInfo]]:
    """Detections in the receiver frame and the fusion diagnostics (empty for ego/early/late)."""
    check_method(method)
    if method != "late":
        fused, infos = fuse_frame_with_info(detector, frame, method, cfg)
        return _decode(detector, fused[None], cfg, score_threshold)[0], infos
    receiver, senders = frame.receiver, select_senders(frame, cfg)
    clouds = [a.points for a in [receiver] + senders]  # every agent detects in its own frame
    maps = detector.encode_batch(points_tensors(clouds, _device_of(detector)))  # (1 + K, C, H, W)
    per_agent = _decode(detector, maps, cfg, score_threshold)  # each in its own sensor frame
    merged = late_fusion(per_agent[0], per_agent[1:], sender_transforms(receiver, senders),
                         detector.cfg.grid, nms_iou=cfg.nms_iou, max_boxes=cfg.max_boxes)
    return merged, []


def detect_frame(detector, frame: CoopFrame, method: str, cfg: FusionConfig,
                 score_threshold: float = 0.1) -> Detections:
    """Detections of one frame in the receiver frame, for any of METHODS and OPTIONAL_METHODS (no grad)."""
    return detect_frame_with_info(detector, frame, method, cfg, score_threshold)[0]


class CooperativeInference:
    """A detector, a FusionConfig and a device held together: ``infer(frame, "coff") -> Detections``."""

    def __init__(self, detector, cfg: FusionConfig | None = None, device: str | torch.device | None = None,
                 score_threshold: float = 0.1):
        self.device = torch.device(resolve_device(device))
        self.detector = detector.to(self.device).eval()
        self.cfg = cfg or FusionConfig()
        self.score_threshold = score_threshold

    @classmethod
    def from_weights(cls, weights: str = "default", cfg: FusionConfig | None = None,
                     device: str | None = None, score_threshold: float = 0.1,
                     backend: str | None = None) -> "CooperativeInference":
        """Load ``coff.model.detector.load_detector(weights)`` and wrap it.

        Without ``cfg``, the alignment is the one the weights were trained with (their config's
        ``fusion.align``) and every other constant :class:`FusionConfig`'s default (the calibrated ones).  ``backend``: the inference backend of
        the dense parts (:func:`coff.model.runtime.accelerate`; default: the process default, eager torch).
        """
        device = resolve_device(device)
        if cfg is None:
            cfg = FusionConfig(align=trained_alignment(weights))
        return cls(load_detector(weights, device=device, backend=backend), cfg, device, score_threshold)

    def __call__(self, frame: CoopFrame, method: str = "coff") -> Detections:
        return detect_frame(self.detector, frame, method, self.cfg, self.score_threshold)

    def with_info(self, frame: CoopFrame, method: str = "coff") -> tuple[Detections, list[FusionInfo]]:
        """Detections and the per-sender FusionInfo (S, X, A_o/A) of one frame."""
        return detect_frame_with_info(self.detector, frame, method, self.cfg, self.score_threshold)
