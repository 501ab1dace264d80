"""Encode and fuse: one frame's agents encoded once per detector, then every variant fused and decoded.

Each detector encodes the receiver and the selected senders once (:func:`encode_frame`); the
variants that detector runs reuse those maps, so only fusion + head + decode is repeated per
variant (:func:`run_variants`).  Two checks happen inside fusion, because they act on sender
maps: the PGD attack of :mod:`coff.eval.received` and the defence's map density check
(``EncodedFrame.check_density``, :func:`coff.fusion.defence.dense_share`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from coff.data.types import CoopFrame, Detections
from coff.eval.received import MapAttack, attacked_maps, nearest_subset
from coff.eval.records import Variant
from coff.fusion.config import FusionConfig
from coff.fusion.defence import MAX_DENSE_SHARE, dense_share
from coff.fusion.late import late_fusion
from coff.fusion.pipeline import (MAP_METHODS, METHODS, OPTIONAL_METHODS, build_fusion, decode_heads, detect_frame,
                                  points_tensors, receiver_grid_views, sender_clouds)
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import sender_to_receiver

HEAD_BATCH = 4  # fused maps run through the head together (about 2x faster than one by one on CPU)


@dataclass
class EncodedFrame:
    """One detector's maps of one frame: receiver first, then the selected senders in order.

    With ``align: points`` the senders' own-frame maps are needed only for late fusion and the
    showcases, so they are encoded on first use (:meth:`own_maps`), not for every frame.
    """

    maps: torch.Tensor  # (1 + K, C, H, W) each agent in its own frame; (1, C, H, W) while ``pending``
    transforms: list[np.ndarray]  # K sender->receiver 4x4
    fusion: FusionConfig  # its align / resample decide how senders reach the receiver grid
    detector: object
    aligned: torch.Tensor | None = None  # (K, C, H, W) senders encoded from aligned points (align: points)
    pending: list[torch.Tensor] | None = None  # sender clouds not yet encoded in their own frame
    agent_detections: list[Detections] | None = None  # each agent's own detections (own frame)
    warped: torch.Tensor | None = None  # (K, C, H, W) sender maps in the receiver grid
    masks: torch.Tensor | None = None  # (K, H, W) overlap masks
    attack: MapAttack | None = None  # a PGD attack by one sender, applied in fused_map
    check_density: bool = False  # the defence's map check: drop a sender whose map is implausibly dense
    dense_senders: set = field(default_factory=set)  # positions (into the frame's senders) it dropped
    message: str = ""  # a coff.v2v.share.MessageConfig spec the senders' maps cross the wire as ("": in memory)
    received: torch.Tensor | None = None  # (K, C, H, W) sender maps as the receiver gets them back (received_maps())
    message_bytes: list[int] = field(default_factory=list)  # each sender's message size (with a message)
    delivered: list[bool] | None = None  # per sender: made the frame's deadline on the link (None: no link model)

    def own_maps(self) -> torch.Tensor:
        """(1 + K, C, H, W): the receiver and every sender encoded in its own frame."""
        if self.pending:
            with torch.no_grad():
                self.maps = torch.cat([self.maps, self.detector.encode_batch(self.pending)])
        self.pending = None
        return self.maps

    def agents_detected(self, score_threshold: float) -> list[Detections]:
        """Each agent's own detections (its own frame), decoded once per frame."""
        if self.agent_detections is None:
            self.agent_detections = decode(self.detector, self.own_maps(), self.fusion, score_threshold)
        return self.agent_detections

    def fusion_inputs(self) -> torch.Tensor:
        """(1 + K, C, H, W): the receiver's map and the sender maps as :func:`fuse_maps` takes them."""
        return torch.cat([self.maps[:1], self.received_maps()])

    def sent_maps(self) -> torch.Tensor:
        """(K, C, H, W): the sender maps as computed, before the wire (aligned ones with ``align: points``)."""
        return self.aligned if self.fusion.align == "points" and self.aligned is not None else self.own_maps()[1:]

    def with_message(self, message: str) -> "EncodedFrame":
        """A copy of this encoding whose senders reach the receiver through ``message`` (no new encode)."""
        return dataclasses.replace(self, message=message, received=None, message_bytes=[], delivered=None,
                                   warped=None, masks=None, agent_detections=None, dense_senders=set())

    def received_maps(self) -> torch.Tensor:
        """(K, C, H, W): what the receiver gets of each sender's map, made on first use (a detector that
        fuses nothing never pays for it): the decode of a real message of ``message`` (the broadcast, so
        ``align: features`` only; its sizes in ``message_bytes``), else the detector's codec round trip
        (nothing changes without a codec)."""
        if self.received is None:
            with torch.no_grad():
                self.received = self._through_the_wire(self.sent_maps())
        return self.received

    def _through_the_wire(self, sent: torch.Tensor) -> torch.Tensor:
        from coff.v2v.share import MessageConfig, requested_cells, round_trip

        if not self.message or self.fusion.align == "points" or len(sent) == 0:
            return self.detector.over_the_wire(sent)
        cfg, grid, received = MessageConfig.parse(self.message), self.detector.cfg.grid, []
        for fmap, T_s2r in zip(sent, self.transforms):
            request = None if cfg.request is None else requested_cells(self.maps[0], np.linalg.inv(T_s2r), grid)
            restored, size = round_trip(self.detector, fmap, cfg, request)
            received.append(restored)
            self.message_bytes.append(size)
        return torch.stack(received)

    def warp(self, grid: BEVGrid) -> tuple[torch.Tensor, torch.Tensor]:
        """Senders in the receiver grid, once per frame; every fusion variant reuses the result."""
        if self.warped is None:
            self.warped, self.masks = receiver_grid_views(self.fusion_inputs()[1:], self.transforms, grid,
                                                          self.fusion)
        return self.warped, self.masks


def encode_frame(detector, frame: CoopFrame, senders: Sequence[int], fusion_cfg: FusionConfig,
                 message: str = "") -> EncodedFrame:
    """Encode the receiver with the senders as fusion sees them (own frame, or aligned points) in one batch;
    ``message``: how the senders' maps reach the receiver (:meth:`EncodedFrame.received_maps`)."""
    encoded = _encode_agents(detector, frame, senders, fusion_cfg)
    encoded.message = message
    return encoded


def _encode_agents(detector, frame: CoopFrame, senders: Sequence[int], fusion_cfg: FusionConfig) -> EncodedFrame:
    device = next(detector.parameters()).device
    agents = [frame.agents[0]] + [frame.agents[i] for i in senders]
    transforms = [sender_to_receiver(a.pose, frame.receiver.pose) for a in agents[1:]]
    own = points_tensors([a.points for a in agents], device)
    if fusion_cfg.align == "points" and len(agents) > 1:
        aligned = points_tensors(sender_clouds(agents[1:], transforms, detector.cfg.grid, fusion_cfg), device)
        with torch.no_grad():
            maps = detector.encode_batch(own[:1] + aligned)  # (1 + K, C, H, W)
        return EncodedFrame(maps[:1], transforms, fusion_cfg, detector, aligned=maps[1:], pending=own[1:])
    with torch.no_grad():
        maps = detector.encode_batch(own)  # (1 + K, C, H, W)
    return EncodedFrame(maps, transforms, fusion_cfg, detector)


def encode_detectors(weights, frame: CoopFrame, senders: Sequence[int], fusion_cfg: FusionConfig,
                     variants: Sequence[Variant], done: dict[str, EncodedFrame],
                     message: str = "") -> dict[str, EncodedFrame | None]:
    """Detector key -> its encoding of the frame (``done`` reused; None for a detector that runs only early fusion)."""
    needs_maps = {v.weights for v in variants if v.method != "early"}
    return {key: done[key] if key in done else
            encode_frame(det, frame, senders, weights.fusion_for(key, fusion_cfg), message) if key in needs_maps
            else None for key, det in weights.detectors.items()}


def decode(detector, fused: torch.Tensor, fusion_cfg: FusionConfig, score_threshold: float) -> list[Detections]:
    """Head + decode of (B, C, H, W) maps, HEAD_BATCH at a time."""
    out = []
    with torch.no_grad():
        for start in range(0, len(fused), HEAD_BATCH):
            head = detector.head(fused[start:start + HEAD_BATCH])  # (b, C, H, W) -> head maps
            out += decode_heads(detector, head, fusion_cfg, score_threshold)
    return out


def used_senders(frame: CoopFrame, senders: Sequence[int], variant: Variant) -> list[int]:
    """Positions (into ``senders``) of the senders ``variant`` fuses: all, or its ``n_senders`` nearest."""
    return list(range(len(senders))) if variant.n_senders is None else nearest_subset(frame, senders, variant.n_senders)


def fused_map(detector, encoded: EncodedFrame, frame: CoopFrame, senders: Sequence[int],
              variant: Variant) -> tuple[torch.Tensor, list]:
    """The (C, H, W) map a map-level variant (ego, fcooper, coff_noenh, coff, attfuse, provmax) hands to the head."""
    if variant.method == "ego":
        return encoded.maps[0], []
    used = [k for k in used_senders(frame, senders, variant) if encoded.delivered is None or encoded.delivered[k]]
    strategy = build_fusion(variant.method, variant.fusion, detector)
    if not used:
        return strategy.fuse_with_info(encoded.maps[0], [], [])
    warped, masks = encoded.warp(detector.cfg.grid)
    maps, cells = [warped[k] for k in used], [masks[k] for k in used]
    maps = attacked_maps(encoded.attack, detector, strategy, encoded.maps[0], maps, cells, used)
    if encoded.check_density:
        maps, cells = _without_dense(encoded, used, maps, cells)
    with torch.no_grad():
        return strategy.fuse_with_info(encoded.maps[0], maps, cells)


def _without_dense(encoded: EncodedFrame, used: Sequence[int], maps: list, cells: list) -> tuple[list, list]:
    """The defence's map check: senders whose map is implausibly dense are left out (and remembered)."""
    dense = [k for k, (m, c) in zip(used, zip(maps, cells)) if dense_share(m, c) > MAX_DENSE_SHARE]
    encoded.dense_senders.update(dense)
    return [m for k, m in zip(used, maps) if k not in dense], [c for k, c in zip(used, cells) if k not in dense]


def box_level(detector, encoded: EncodedFrame, frame: CoopFrame, senders: Sequence[int], variant: Variant,
              score_threshold: float) -> Detections:
    """Detections of late fusion (boxes merged) or early fusion (points merged, one more encode)."""
    used = used_senders(frame, senders, variant)
    if variant.method == "late":
        dets = encoded.agents_detected(score_threshold)
        return late_fusion(dets[0], [dets[1 + k] for k in used], [encoded.transforms[k] for k in used],
                           detector.cfg.grid, nms_iou=variant.fusion.nms_iou, max_boxes=variant.fusion.max_boxes)
    if variant.method == "early":
        agents = [frame.agents[0]] + [frame.agents[senders[k]] for k in used]
        sub = CoopFrame(frame.scenario, frame.timestamp, agents, frame.gt, camera=frame.camera)
        with torch.no_grad():
            return detect_frame(detector, sub, "early", dataclasses.replace(variant.fusion, comm_range_m=None),
                                score_threshold=score_threshold)
    raise ValueError(f"unknown method {variant.method!r} (known: {METHODS + OPTIONAL_METHODS})")


def run_variants(detector, encoded: EncodedFrame, frame: CoopFrame, senders: Sequence[int],
                 variants: Sequence[Variant], score_threshold: float) -> dict[str, tuple[Detections, list]]:
    """Every variant on one encoded frame: map-level ones fused then decoded in head batches."""
    out, pending = {}, []
    for variant in variants:
        if variant.method in MAP_METHODS:
            fused, infos = fused_map(detector, encoded, frame, senders, variant)
            pending.append((variant, fused, infos))
        else:
            out[variant.name] = (box_level(detector, encoded, frame, senders, variant, score_threshold), [])
    if pending:
        fusion_cfg = pending[0][0].fusion  # decode constants (nms_iou, max_boxes, pre_nms) are shared by all variants
        dets = decode(detector, torch.stack([f for _, f, _ in pending]), fusion_cfg, score_threshold)
        for (variant, _, infos), d in zip(pending, dets):
            out[variant.name] = (d, list(infos))
    return out


def info_dict(info) -> dict:
    """A fusion diagnostic (dataclass or dict) -> plain dict of floats / lists."""
    raw = dataclasses.asdict(info) if dataclasses.is_dataclass(info) else dict(info)
    out = {}
    for key, value in raw.items():
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        if isinstance(value, np.ndarray):
            value = np.ravel(value).astype(float).tolist()  # (1,) mean_l2 or (C,) per_channel
        out[key] = value
    return out
