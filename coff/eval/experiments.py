"""The paper's experiments: run every method over a split once, then compute every number.

One pass over the frames encodes each agent once per detector and runs all *variants* from
those maps (the six methods, CoFF with other Y / X constants, 1-3 senders, the other S reading):
only fusion + head + decode is repeated per variant.  Detections are kept per frame with scores
down to ``EvalConfig.cache_score_threshold`` so that AP over all scores and the 0.3 / 0.5
confidence thresholds all come from that one pass.  :func:`summarize` then turns the cached
records into the ``metrics.json`` document (schema: docs/report-format.md).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from coff.channel.perturb import Perturbation, attacker_index
from coff.channel.pgd import pgd_sender_map
from coff.data.opv2v import read_protocol
from coff.data.types import CoopFrame, Detections
from coff.eval import bandwidth, metrics
from coff.fusion.config import FusionConfig
from coff.fusion.defence import (MAX_DENSE_SHARE, DefenceConfig, dense_share, filter_detections, flag_refuted,
                                 points_by_azimuth, sender_disagrees)
from coff.fusion.late import late_fusion
from coff.fusion.pipeline import (MAP_METHODS, METHODS, build_fusion, detect_frame, points_tensors,
                                  receiver_grid_views, select_senders, sender_clouds)
from coff.fusion.warp import coverage_masks
from coff.geometry.boxes import box_corners, points_in_boxes, transform_boxes
from coff.geometry.camera import boxes_in_fov, dontcare_ignored
from coff.geometry.conventions import NEAR_FAR_SPLIT_M
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import sender_to_receiver, yaw_of

KINDS = ("multilane", "intersection", "parking")  # the paper's three table rows
PAPER_LIDAR = {"multilane": "hdl64", "intersection": "vlp16", "parking": "vlp16"}
FEATURE_METHODS = ("fcooper", "coff_noenh", "coff")
SCENARIOS = (*KINDS, "all")
BINS = ("near", "far")
X_PARAMS = ("t1", "t2", "c1", "c2", "x_max")
TRAINED = "coff_trained"
GT_RULES = ("coff", "opencood")


@dataclass
class EvalConfig:
    """What counts as ground truth, how matching is done, and which studies run."""

    iou_threshold: float = 0.5
    score_threshold: float = 0.5  # the paper's confidence threshold
    low_score_threshold: float = 0.3  # the paper's other threshold
    cache_score_threshold: float = 0.05  # detections kept per frame (AP runs over these)
    near_far_m: float = NEAR_FAR_SPLIT_M
    min_points: int = 1  # GT counts with >= this many points in any agent; 0 = every car in range
    gt_rule: str = "coff"  # "coff": BEV centre in range + min_points; "opencood": all 8 corners in range (x, y, z)
    iou: str = "bev"  # "bev" or "3d"
    sensitivity: bool = True  # CoFF with Y = 1..5 and X constants scaled
    senders_study: bool = True  # 1, 2, 3 senders
    y_values: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    x_scales: tuple[float, ...] = (0.5, 1.5)  # each X constant multiplied by these, one at a time
    showcase_per_kind: int = 1  # frames per scenario kind drawn as BEV panels and heatmaps
    range_bin_m: float = 5.0  # width of the by-distance bins
    bootstrap: int = 1000  # frame resamples for the 95 % intervals (coff.eval.stats); 0 = no intervals
    bootstrap_seed: int = 0
    bins: dict[str, tuple[float, float]] = field(init=False)  # {"near": (0, 20), "far": (20, inf)}

    def __post_init__(self):
        if self.iou not in ("bev", "3d"):
            raise ValueError(f"EvalConfig.iou must be 'bev' or '3d', got {self.iou!r}")
        if self.min_points < 0:
            raise ValueError("EvalConfig.min_points must be >= 0")
        if self.gt_rule not in GT_RULES:
            raise ValueError(f"EvalConfig.gt_rule must be one of {GT_RULES}, got {self.gt_rule!r}")
        self.y_values = tuple(float(v) for v in self.y_values)
        self.x_scales = tuple(float(v) for v in self.x_scales)
        self.bins = {"near": (0.0, float(self.near_far_m)), "far": (float(self.near_far_m), math.inf)}

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        out["bins"] = {k: [lo, None if math.isinf(hi) else hi] for k, (lo, hi) in self.bins.items()}
        return out


@dataclass
class Variant:
    """One way of producing detections: a method, its fusion constants, senders and weights."""

    name: str
    method: str
    fusion: FusionConfig
    n_senders: int | None = None  # None: every selected sender (up to fusion.max_senders)
    weights: str = "default"  # key of the WeightSet detector that runs it
    group: str = "main"  # main | senders | y | x | s_mode
    label: str = ""  # what is varied, for the report


@dataclass
class WeightSet:
    """The detectors of one evaluation protocol and which of them runs each method.

    ``paper``: one extractor (trained once, with maxout) runs every method, fusion applied at
    inference.  ``per-method``: each method runs on weights trained with its own fusion in the
    loop (late fusion on the ego weights).  ``align`` is each detector's sender alignment.
    """

    detectors: dict[str, object]
    method_key: dict[str, str]  # method -> detector key
    align: dict[str, str] = field(default_factory=dict)  # detector key -> "features" | "points"
    protocol: str = "paper"

    def key(self, method: str) -> str:
        return self.method_key.get(method, self.method_key["fcooper"])

    def fusion_for(self, key: str, fusion_cfg: FusionConfig) -> FusionConfig:
        return dataclasses.replace(fusion_cfg, align=self.align.get(key, fusion_cfg.align))

    @property
    def grid(self) -> BEVGrid:
        return next(iter(self.detectors.values())).cfg.grid


def paper_weights(detector, trained_detector=None, align: str | None = None) -> WeightSet:
    """One detector for every method (+ the optional CoFF-trained column)."""
    detectors = {"default": detector.eval()}
    method_key = {m: "default" for m in METHODS}
    if trained_detector is not None:
        detectors["trained"] = trained_detector.eval()
        method_key[TRAINED] = "trained"
    aligns = {k: align for k in detectors} if align else {}
    return WeightSet(detectors, method_key, aligns, "paper")


@dataclass
class FrameRecord:
    """Everything the summaries need from one frame, so the detector runs only once."""

    scenario: str
    kind: str
    lidar: str
    timestamp: str
    n_senders: int
    gt_boxes: np.ndarray  # (M, 7) receiver frame, the GT that counts
    gt_stats: dict[str, int]
    detections: dict[str, Detections] = field(default_factory=dict)  # variant name -> receiver frame
    infos: dict[str, list] = field(default_factory=dict)  # variant name -> per-sender fusion infos
    payload_bytes: dict[str, int] = field(default_factory=dict)  # payload kind -> bytes this frame
    sender_yaw_deg: list[float] = field(default_factory=list)  # each used sender's heading relative to the receiver
    gt_receiver_points: np.ndarray | None = None  # (M,) receiver's own points on each counted GT box
    ignored: dict[str, np.ndarray] = field(default_factory=dict)  # variant -> (N,) in a DontCare region (KITTI)
    undefended: dict[str, Detections] = field(default_factory=dict)  # variant -> detections before the box filter
    gated: int = 0  # senders the defence's agreement gate dropped in this frame
    gate_ms: float = 0.0  # time the gate took (receiver side: matching boxes)
    defence: dict[str, dict] = field(default_factory=dict)  # variant -> {"removed", "flagged", "senders", "ms"}


@dataclass
class Showcase:
    """A frame kept for the BEV panels and feature heatmaps."""

    frame: CoopFrame
    kind: str
    sender_order: list[int]
    detections: dict[str, Detections]
    sender_only: Detections  # the first sender's own detections, moved into the receiver frame
    gt_boxes: np.ndarray
    heatmaps: dict[str, np.ndarray]  # (H, W) channel-max images
    overlap: np.ndarray  # (H, W) bool, union of the senders' overlap masks


@dataclass
class ExperimentRun:
    records: list[FrameRecord]
    variants: list[Variant]
    showcases: list[Showcase]
    grid: BEVGrid
    seconds: float
    notes: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------- variants

def build_variants(fusion_cfg: FusionConfig, cfg: EvalConfig, weights: WeightSet) -> list[Variant]:
    """The six methods (+ CoFF-trained in the paper protocol) and every study's variant."""
    def variant(name, method, fusion, **kw) -> Variant:
        key = kw.pop("key", weights.key(method))
        return Variant(name, method, weights.fusion_for(key, fusion), weights=key, **kw)

    variants = [variant(m, m, fusion_cfg) for m in METHODS]
    if TRAINED in weights.method_key:
        variants.append(variant(TRAINED, "coff", fusion_cfg, key=weights.key(TRAINED), label="CoFF-trained weights"))
    other_mode = "per_channel" if fusion_cfg.s_mode == "mean_l2" else "mean_l2"
    variants.append(variant(f"coff_{other_mode}", "coff", dataclasses.replace(fusion_cfg, s_mode=other_mode),
                            group="s_mode", label=f"s_mode={other_mode}"))
    if cfg.senders_study:
        for n in range(1, max(fusion_cfg.max_senders, 1) + 1):
            for m in ("fcooper", "coff"):
                variants.append(variant(f"{m}_s{n}", m, fusion_cfg, n_senders=n, group="senders", label=f"{n} sender(s)"))
    if cfg.sensitivity:
        for y in cfg.y_values:
            variants.append(variant(f"coff_y{y:g}", "coff", dataclasses.replace(fusion_cfg, y=y),
                                    group="y", label=f"Y={y:g}"))
        for name in X_PARAMS:
            for scale in cfg.x_scales:
                value = getattr(fusion_cfg, name) * scale
                try:
                    varied = dataclasses.replace(fusion_cfg, **{name: value})
                except ValueError:  # e.g. t1 > t2: not a valid rule, skip that point
                    continue
                variants.append(variant(f"coff_{name}x{scale:g}", "coff", varied, group="x",
                                        label=f"{name}={value:.3g} ({scale:g}x)"))
    return variants


# ----------------------------------------------------------------------------- per frame

def scenario_kind(name: str) -> str:
    """Scenario folder name -> table row (``intersection_7_000`` -> ``intersection``)."""
    head = name.split("_", 1)[0].lower()
    if head in KINDS:
        return head
    return next((k for k in KINDS if k in name.lower()), "other")


def visible_points(frame: CoopFrame) -> np.ndarray:
    """(M,) points any agent got on each GT box: the file's counts, else counted from the clouds."""
    counts = frame.gt.points_any_agent()
    if frame.gt.visibility or len(frame.gt.boxes) == 0:
        return counts
    # No visibility in the files (real OPV2V, V2V4Real, KITTI): count the points inside each box.
    per_agent = [points_in_boxes(a.points, frame.gt.in_sensor_frame(a.pose)).sum(axis=1) for a in frame.agents]
    return np.max(np.stack(per_agent), axis=0)


def _counted_mask(frame: CoopFrame, grid: BEVGrid, cfg: EvalConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Receiver-frame GT boxes, which of them count, which are in range (by ``cfg.gt_rule``).

    ``coff``: BEV centre inside the grid and >= ``min_points`` points in any agent.  ``opencood``:
    all eight corners inside the grid's x, y and z ranges (OpenCOOD's ``mask_boxes_outside_range``
    on the GT), no visibility test, so cars nobody sees count and trucks taller than the z range
    never do.  A frame with a camera (KITTI) keeps only boxes in its field of view: its labels
    cover nothing else.
    """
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
    return boxes, keep, in_range


def corners_in_range(boxes: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """(N,) boxes whose 8 corners all lie inside the grid's x, y, z ranges (bounds included)."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    corners = box_corners(boxes)  # (N, 8, 3)
    lo = np.array([grid.x_range[0], grid.y_range[0], grid.z_range[0]])
    hi = np.array([grid.x_range[1], grid.y_range[1], grid.z_range[1]])
    return np.all((corners >= lo) & (corners <= hi), axis=(1, 2))


def camera_filtered(frame: CoopFrame, detections: Detections, cfg: EvalConfig) -> tuple[Detections, np.ndarray | None]:
    """A camera-labelled frame (KITTI): the detections in its field of view, and which lie in DontCare.

    Detections outside the image are dropped, as SECOND and PointPillars do before a KITTI
    submission; those in a DontCare region are kept but flagged, so that unmatched they count as
    neither true nor false positives (the KITTI benchmark's rule).
    """
    if frame.camera is None:
        return detections, None
    keep = boxes_in_fov(detections.boxes, frame.camera) if len(detections) else np.zeros(0, dtype=bool)
    kept = Detections(detections.boxes[keep], detections.scores[keep])
    return kept, dontcare_ignored(kept.boxes, frame.camera, cfg.iou_threshold)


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


def selected_senders(frame: CoopFrame, fusion_cfg: FusionConfig) -> list[int]:
    """Indices into ``frame.agents`` of the senders the pipeline uses (its rule), in frame order."""
    chosen = {id(a) for a in select_senders(frame, fusion_cfg)}
    return [i for i, a in enumerate(frame.agents) if i > 0 and id(a) in chosen]


def nearest_subset(frame: CoopFrame, senders: Sequence[int], n: int) -> list[int]:
    """Positions (into ``senders``) of the ``n`` nearest senders, in frame order."""
    receiver_xy = frame.receiver.pose[:2, 3]
    dist = [float(np.hypot(*(frame.agents[i].pose[:2, 3] - receiver_xy))) for i in senders]
    return sorted(np.argsort(dist, kind="stable")[:n].tolist())


def _subframe(frame: CoopFrame, agents: Sequence[int]) -> CoopFrame:
    return CoopFrame(frame.scenario, frame.timestamp, [frame.agents[0]] + [frame.agents[i] for i in agents], frame.gt,
                     camera=frame.camera)


def _device_of(detector) -> torch.device:
    return next(detector.parameters()).device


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
    attack: "MapAttack | None" = None  # a PGD attack by one sender, applied in fused_map
    check_density: bool = False  # the defence's map check: drop a sender whose map is implausibly dense
    dense_senders: set = field(default_factory=set)  # positions (into the frame's senders) it dropped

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
            self.agent_detections = _decode(self.detector, self.own_maps(), self.fusion, score_threshold)
        return self.agent_detections

    def fusion_inputs(self) -> torch.Tensor:
        """(1 + K, C, H, W): the receiver's map and the sender maps as :func:`fuse_maps` takes them."""
        if self.fusion.align == "points" and self.aligned is not None:
            return torch.cat([self.maps[:1], self.aligned])
        return self.own_maps()

    def warp(self, grid: BEVGrid) -> tuple[torch.Tensor, torch.Tensor]:
        """Senders in the receiver grid, once per frame; every fusion variant reuses the result."""
        if self.warped is None:
            self.warped, self.masks = receiver_grid_views(self.fusion_inputs()[1:], self.transforms, grid,
                                                          self.fusion)
        return self.warped, self.masks


def encode_frame(detector, frame: CoopFrame, senders: Sequence[int], fusion_cfg: FusionConfig) -> EncodedFrame:
    """Encode the receiver with the senders as fusion sees them (own frame, or aligned points) in one batch."""
    device = _device_of(detector)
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


HEAD_BATCH = 4  # fused maps run through the head together (about 2x faster than one by one on CPU)


def _decode(detector, fused: torch.Tensor, fusion_cfg: FusionConfig, score_threshold: float) -> list[Detections]:
    """Head + decode of (B, C, H, W) maps, HEAD_BATCH at a time."""
    out = []
    with torch.no_grad():
        for start in range(0, len(fused), HEAD_BATCH):
            head = detector.head(fused[start:start + HEAD_BATCH])  # (b, C, H, W) -> head maps
            out += detector.decode(head, score_threshold=score_threshold, nms_iou=fusion_cfg.nms_iou,
                                   max_boxes=fusion_cfg.max_boxes)
    return out


def _used(frame: CoopFrame, senders: Sequence[int], variant: Variant) -> list[int]:
    return list(range(len(senders))) if variant.n_senders is None else nearest_subset(frame, senders, variant.n_senders)


def fused_map(detector, encoded: EncodedFrame, frame: CoopFrame, senders: Sequence[int],
              variant: Variant) -> tuple[torch.Tensor, list]:
    """The (C, H, W) map a map-level variant (ego, fcooper, coff_noenh, coff) hands to the head."""
    if variant.method == "ego":
        return encoded.maps[0], []
    used = _used(frame, senders, variant)
    strategy = build_fusion(variant.method, variant.fusion)
    if not used:
        return strategy.fuse_with_info(encoded.maps[0], [], [])
    warped, masks = encoded.warp(detector.cfg.grid)
    maps, cells = [warped[k] for k in used], [masks[k] for k in used]
    attack = encoded.attack
    if attack is not None and attack.sender in used:
        at = used.index(attack.sender)
        with torch.enable_grad():
            maps[at] = pgd_sender_map(detector, strategy, encoded.maps[0], maps, cells, at, attack.gt_boxes,
                                      attack.eps, attack.steps)
    if encoded.check_density:
        dense = [k for k, (m, c) in zip(used, zip(maps, cells)) if dense_share(m, c) > MAX_DENSE_SHARE]
        encoded.dense_senders.update(dense)
        maps, cells = [m for k, m in zip(used, maps) if k not in dense], [c for k, c in zip(used, cells) if k not in dense]
    with torch.no_grad():
        return strategy.fuse_with_info(encoded.maps[0], maps, cells)


@dataclass
class MapAttack:
    """PGD by the sender at position ``sender`` of the frame's selected senders (coff.channel.pgd)."""

    sender: int
    gt_boxes: np.ndarray  # (M, 7) receiver frame: the white-box attacker knows where the cars are
    eps: float
    steps: int


def box_level(detector, encoded: EncodedFrame, frame: CoopFrame, senders: Sequence[int], variant: Variant,
              score_threshold: float) -> Detections:
    """Detections of late fusion (boxes merged) or early fusion (points merged, one more encode)."""
    used = _used(frame, senders, variant)
    if variant.method == "late":
        dets = encoded.agents_detected(score_threshold)
        return late_fusion(dets[0], [dets[1 + k] for k in used], [encoded.transforms[k] for k in used],
                           detector.cfg.grid, nms_iou=variant.fusion.nms_iou, max_boxes=variant.fusion.max_boxes)
    if variant.method == "early":
        with torch.no_grad():
            sub = _subframe(frame, [senders[k] for k in used])
            return detect_frame(detector, sub, "early", dataclasses.replace(variant.fusion, comm_range_m=None),
                                score_threshold=score_threshold)
    raise ValueError(f"unknown method {variant.method!r} (known: {METHODS})")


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
        fusion_cfg = pending[0][0].fusion  # decode constants (nms_iou, max_boxes) are shared by all variants
        dets = _decode(detector, torch.stack([f for _, f, _ in pending]), fusion_cfg, score_threshold)
        for (variant, _, infos), d in zip(pending, dets):
            out[variant.name] = (d, list(infos))
    return out


def payload_bytes(frame: CoopFrame, senders: Sequence[int], encoded: EncodedFrame,
                  sender_detections: Sequence[Detections], grid: BEVGrid) -> dict[str, int]:
    """Bytes the receiver gets this frame, per payload kind, summed over the senders used.

    Maps are measured on ``encoded`` (the F-Cooper weights' sender maps, as sent), boxes on
    ``sender_detections`` (the late-fusion weights' per-sender detections).
    """
    out = {"early": sum(bandwidth.raw_points_bytes(len(frame.agents[i].points)) for i in senders)}
    for sender_map in encoded.fusion_inputs()[1:]:
        for name, size in bandwidth.map_payloads(sender_map, grid).items():
            out[name] = out.get(name, 0) + size
    for name in ("dense32", "dense16", "sparse16", "sparse32"):
        out.setdefault(name, 0)
    out["late"] = sum(bandwidth.boxes_bytes(len(d)) for d in sender_detections)
    out["n_senders"] = len(senders)
    return out


def _showcase(detector, frame: CoopFrame, kind: str, senders: Sequence[int], encoded: EncodedFrame,
              record: FrameRecord, fusion_cfg: FusionConfig, score_threshold: float) -> Showcase:
    grid = detector.cfg.grid
    warped, masks = encoded.warp(grid)  # (K, C, H, W), (K, H, W)
    with torch.no_grad():
        fcooper = build_fusion("fcooper", fusion_cfg).fuse(encoded.maps[0], list(warped), list(masks))
        coff = build_fusion("coff", fusion_cfg).fuse(encoded.maps[0], list(warped), list(masks))

    def channel_max(m: torch.Tensor) -> np.ndarray:
        return m.detach().amax(dim=0).float().cpu().numpy()

    heatmaps = {"receiver": channel_max(encoded.maps[0]), "warped sender 1": channel_max(warped[0]),
                "F-Cooper fused": channel_max(fcooper), "CoFF fused": channel_max(coff)}
    first = encoded.agents_detected(score_threshold)[1]
    sender_only = Detections(transform_boxes(first.boxes, encoded.transforms[0]), first.scores)
    return Showcase(frame, kind, list(senders), dict(record.detections), sender_only, record.gt_boxes,
                    heatmaps, masks.any(dim=0).cpu().numpy())


def process_frame(weights: WeightSet, frame: CoopFrame, variants: Sequence[Variant], fusion_cfg: FusionConfig,
                  cfg: EvalConfig, lidar: str = "", perturbation: Perturbation | None = None,
                  defence: DefenceConfig | None = None) -> tuple[FrameRecord, dict[str, EncodedFrame], list[int]]:
    """Run every variant on one frame; returns its record, the encodings and the senders used.

    ``frame`` is already what the receiver gets (:func:`coff.channel.perturb.perturb_frame`); a PGD
    ``perturbation`` is applied here, inside fusion, and ``defence`` filters every cooperative
    variant's boxes (the undefended ones stay in ``record.undefended``).
    """
    detectors = weights.detectors
    grid = weights.grid
    senders = selected_senders(frame, fusion_cfg)
    gt_boxes, gt_stats = counted_gt(frame, grid, cfg)
    kind = scenario_kind(frame.scenario)
    record = FrameRecord(frame.scenario, kind, lidar, frame.timestamp, len(senders), gt_boxes, gt_stats)
    record.gt_receiver_points = receiver_points(frame, grid, cfg)
    # A detector that runs only early fusion never needs the agents' own maps.
    needs_maps = {v.weights for v in variants if v.method != "early"}
    late_key = weights.key("late")
    late = encode_frame(detectors[late_key], frame, senders, weights.fusion_for(late_key, fusion_cfg))
    if defence is not None and defence.enabled and senders:
        kept = _gate(record, late, senders, cfg)
        if len(kept) < len(senders):  # every method fuses only the senders that agree
            senders = kept
            late = encode_frame(detectors[late_key], frame, senders, weights.fusion_for(late_key, fusion_cfg))
    # each detector encodes once, with the senders the gate kept (late's encoding serves its own key)
    encoded = {key: late if key == late_key else
               encode_frame(det, frame, senders, weights.fusion_for(key, fusion_cfg)) if key in needs_maps else None
               for key, det in detectors.items()}
    _arm_attack(encoded, frame, senders, perturbation)
    receiver_rays, coverage = None, None
    if defence is not None and defence.enabled and senders:
        start = time.perf_counter()  # once per frame: the receiver's rays and the senders' overlaps
        receiver_rays = points_by_azimuth(frame.receiver.points)
        transforms = [sender_to_receiver(frame.agents[i].pose, frame.receiver.pose) for i in senders]
        coverage = list(coverage_masks(transforms, grid))
        record.gate_ms += 1e3 * (time.perf_counter() - start)
    for e in encoded.values():
        if e is not None:
            e.check_density = receiver_rays is not None
    for key, detector in detectors.items():
        todo = [v for v in variants if v.weights == key
                and (v.n_senders is None or v.n_senders <= len(senders))]
        for name, (dets, infos) in run_variants(detector, encoded[key], frame, senders, todo,
                                                cfg.cache_score_threshold).items():
            if receiver_rays is not None and senders and name != "ego":
                dets = _defended(record, name, dets, receiver_rays, coverage, grid, defence)
                dense = len(encoded[key].dense_senders) if encoded[key] is not None else 0
                block = record.defence[name]
                block["dense"], block["gated"] = dense, record.gated
                block["senders"] += record.gated
                block["ms"] += record.gate_ms
                block["flagged"] = min(block["senders"], block["flagged"] + dense + record.gated)
            record.detections[name], ignored = camera_filtered(frame, dets, cfg)
            if ignored is not None:
                record.ignored[name] = ignored
            if infos:
                record.infos[name] = [_info_dict(i) for i in infos]
    if record.gated and not senders:  # every sender gated: the methods ran as ego, say why
        for name in record.detections:
            if name != "ego":
                record.defence[name] = {"removed": 0, "flagged": record.gated, "senders": record.gated,
                                        "ms": record.gate_ms, "dense": 0, "gated": record.gated}
    late = encoded[weights.key("late")]  # its agents' own detections give the boxes' bytes
    record.payload_bytes = payload_bytes(frame, senders, encoded[weights.key("fcooper")],
                                         late.agents_detected(cfg.cache_score_threshold)[1:], grid)
    record.sender_yaw_deg = [float(np.degrees(yaw_of(T))) for T in late.transforms]
    return record, encoded, senders


def _gate(record: FrameRecord, late: EncodedFrame, senders: Sequence[int], cfg: EvalConfig) -> list[int]:
    """The defence's agreement gate: the senders kept; what it dropped and its time go into the record."""
    late.agents_detected(cfg.cache_score_threshold)  # decoded for late fusion anyway: the senders' boxes
    start = time.perf_counter()
    kept = agreeing_senders(late, senders, cfg)
    record.gate_ms = 1e3 * (time.perf_counter() - start)
    record.gated = len(senders) - len(kept)
    record.n_senders = len(kept)
    return kept


def agreeing_senders(late: EncodedFrame, senders: Sequence[int], cfg: EvalConfig) -> list[int]:
    """The senders whose own boxes agree with the receiver's where both see the same cars.

    Uses the agents' own-frame detections that late fusion decodes anyway (a sender would send its
    boxes with its map: a few kB), moved by the pose each sender claims.
    """
    own = late.agents_detected(cfg.cache_score_threshold)
    kept = []
    for k, agent in enumerate(senders):
        boxes = transform_boxes(own[1 + k].boxes, late.transforms[k])
        disagrees, _, _ = sender_disagrees(own[0].boxes, own[0].scores, boxes, own[1 + k].scores)
        if not disagrees:
            kept.append(agent)
    return kept


def _arm_attack(encoded: dict, frame: CoopFrame, senders: Sequence[int], perturbation: Perturbation | None) -> None:
    """Give every encoding the PGD attack of the frame's malicious sender (the nearest one)."""
    if perturbation is None or perturbation.attack != "pgd":
        return
    a = attacker_index(frame)
    if a is None or 1 + a not in senders:
        return
    attack = MapAttack(senders.index(1 + a), frame.gt_in_receiver_frame(), perturbation.pgd_eps, perturbation.pgd_steps)
    for e in encoded.values():
        if e is not None:
            e.attack = attack


def _defended(record: FrameRecord, name: str, dets: Detections, rays, coverage: list, grid: BEVGrid,
              defence: DefenceConfig) -> Detections:
    """The boxes the receiver's own rays do not refute; what was removed and who is flagged go into the record."""
    start = time.perf_counter()
    kept, removed = filter_detections(dets, rays, defence)
    flagged = flag_refuted(dets, removed, coverage, grid, defence)
    record.undefended[name] = dets
    record.defence[name] = {"removed": int(removed.sum()), "flagged": int(sum(flagged)), "senders": len(coverage),
                            "ms": 1e3 * (time.perf_counter() - start)}
    return kept


def _info_dict(info) -> dict:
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


def run_experiments(weights, frames: Iterable[CoopFrame], fusion_cfg: FusionConfig | None = None,
                    cfg: EvalConfig | None = None, trained_detector=None, lidar_of: dict[str, str] | None = None,
                    n_frames: int | None = None, progress: bool = True, perturbation: Perturbation | None = None,
                    defence: DefenceConfig | None = None) -> ExperimentRun:
    """One pass over ``frames``: every variant's detections cached per frame, plus showcases.

    ``weights`` is a :class:`WeightSet`, or one detector (the paper protocol, with
    ``trained_detector`` as the optional CoFF-trained column).  ``frames`` are what the receiver
    gets; ``perturbation`` adds a PGD attack inside fusion and ``defence`` (None: off) filters the
    cooperative methods' boxes (:func:`process_frame`).
    """
    fusion_cfg = fusion_cfg or FusionConfig()
    cfg = cfg or EvalConfig()
    if not isinstance(weights, WeightSet):
        weights = paper_weights(weights, trained_detector)
    notes = []
    if weights.protocol == "paper" and TRAINED not in weights.method_key:
        notes.append("coff_trained: no CoFF-trained weights found, column skipped.")
    variants = build_variants(fusion_cfg, cfg, weights)
    records, showcases, shown = [], [], {}
    start = time.perf_counter()
    show_key = weights.key("fcooper")
    for frame in tqdm(frames, total=n_frames, desc="eval frames", disable=not progress, unit="frame"):
        scenario_lidar = (lidar_of or {}).get(frame.scenario, "")
        record, encoded, senders = process_frame(weights, frame, variants, fusion_cfg, cfg, scenario_lidar,
                                                 perturbation, defence)
        records.append(record)
        if senders and shown.get(record.kind, 0) < cfg.showcase_per_kind:
            showcases.append(_showcase(weights.detectors[show_key], frame, record.kind, senders, encoded[show_key],
                                       record, weights.fusion_for(show_key, fusion_cfg), cfg.cache_score_threshold))
            shown[record.kind] = shown.get(record.kind, 0) + 1
    if records and not any(r.n_senders for r in records):
        notes.append("No frame has a sender (single-agent data such as KITTI): every cooperative method ran on "
                     "the receiver alone, so the columns differ only by their weights.")
    return ExperimentRun(records, variants, showcases, weights.grid, time.perf_counter() - start, notes)


# ----------------------------------------------------------------------------- numbers

def _finite(value) -> float | None:
    """NaN / inf -> None so the JSON has null, numpy scalars -> float."""
    value = float(value)
    return value if math.isfinite(value) else None


def metric_frames(records: Sequence[FrameRecord], variant: str) -> list:
    """The records that have ``variant`` as the metrics module's per-frame inputs."""
    return [metrics.FrameEval(r.detections[variant].boxes, r.detections[variant].scores, r.gt_boxes,
                              pred_ignore=r.ignored.get(variant))
            for r in records if variant in r.detections]


def _block(result: dict) -> dict:
    return {k: (_finite(result[k]) if k in ("precision", "recall", "ap") else int(result[k]))
            for k in ("precision", "recall", "ap", "tp", "fp", "gt")}


EMPTY_BLOCK = {"precision": None, "recall": None, "ap": None, "tp": 0, "fp": 0, "gt": 0}


def evaluate_records(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig,
                     score_threshold: float | None = None) -> dict[str, dict]:
    """``{"near", "far", "all"} -> {precision, recall, ap, tp, fp, gt}`` of one variant."""
    frames = metric_frames(records, variant)
    if not frames:
        return {b: dict(EMPTY_BLOCK) for b in (*BINS, "all")}
    result = metrics.evaluate(frames, iou_threshold=cfg.iou_threshold,
                              score_threshold=cfg.score_threshold if score_threshold is None else score_threshold,
                              bins=cfg.bins, iou=cfg.iou)
    return {b: _block(result[b]) for b in (*BINS, "all")}


def by_scenario(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig, score_threshold=None) -> dict:
    """``SCENARIO -> near/far/all blocks`` for the three rows and all frames together."""
    out = {kind: evaluate_records([r for r in records if r.kind == kind], variant, cfg, score_threshold)
           for kind in KINDS}
    out["all"] = evaluate_records(records, variant, cfg, score_threshold)
    return out


def improvement_pct(new: float | None, base: float | None) -> float | None:
    """(new - base) / base in %; None when either is missing or base is 0."""
    if new is None or base is None or base == 0:
        return None
    return 100.0 * (new - base) / base


def per_frame_recalls(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per bin: (ego recall, ``variant`` recall) of every frame that has both (NaN: no GT in the bin)."""
    both = [r for r in records if variant in r.detections and "ego" in r.detections]
    out = {}
    for b, distance_range in cfg.bins.items():
        if not both:
            out[b] = (np.zeros(0), np.zeros(0))
            continue
        out[b] = tuple(metrics.per_frame_recall(metric_frames(both, v), iou_threshold=cfg.iou_threshold,
                                                score_threshold=cfg.score_threshold, iou=cfg.iou,
                                                distance_range=distance_range) for v in ("ego", variant))
    return out


def per_frame_improvement(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig) -> dict[str, list[float]]:
    """Per frame and bin: recall improvement of ``variant`` over ego in % (frames ego misses all are dropped)."""
    out = {}
    for b, (ego, new) in per_frame_recalls(records, variant, cfg).items():
        keep = np.isfinite(ego) & (ego > 0)  # no GT in the bin (NaN) or ego found none: undefined ratio
        out[b] = (100.0 * (new[keep] - ego[keep]) / ego[keep]).tolist()
    return out


def per_frame_gain_points(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig) -> dict[str, list[float]]:
    """Per frame and bin: recall of ``variant`` minus ego's, in percentage points (every frame with GT there)."""
    out = {}
    for b, (ego, new) in per_frame_recalls(records, variant, cfg).items():
        keep = np.isfinite(ego)
        out[b] = (100.0 * (new[keep] - ego[keep])).tolist()
    return out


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
    far = math.hypot(max(abs(grid.x_range[0]), abs(grid.x_range[1])), max(abs(grid.y_range[0]), abs(grid.y_range[1])))
    return np.arange(0.0, far + cfg.range_bin_m, cfg.range_bin_m)


def recall_by_distance(records: Sequence[FrameRecord], variant: str, cfg: EvalConfig, edges: np.ndarray) -> dict:
    """Recall and precision per distance bin at IoU / confidence 0.5."""
    frames = metric_frames(records, variant)
    if not frames:
        return {"edges": edges.tolist(), "recall": [], "precision": [], "gt": []}
    result = metrics.by_distance(frames, edges, iou_threshold=cfg.iou_threshold,
                                 score_threshold=cfg.score_threshold, iou=cfg.iou)  # arrays per bin
    return {"edges": [float(e) for e in edges], "recall": [_finite(v) for v in result["recall"]],
            "precision": [_finite(v) for v in result["precision"]], "gt": [int(v) for v in result["gt"]]}


def effective_range(ranges: np.ndarray, by_dist: dict) -> dict:
    """Max and 95th-percentile detected range, and where by-distance recall first drops below 50%."""
    below = None
    for lo, recall, gt in zip(by_dist["edges"], by_dist["recall"], by_dist["gt"]):
        if gt and (recall is None or recall < 0.5):
            below = lo
            break
    return {"max_m": _finite(ranges.max()) if len(ranges) else None,
            "p95_m": _finite(np.percentile(ranges, 95)) if len(ranges) else None,
            "near_share": _finite(np.mean(ranges < NEAR_FAR_SPLIT_M)) if len(ranges) else None,
            "recall_below_50pct_from_m": below, "detected": int(len(ranges))}


def _percentiles(values: Sequence[float]) -> dict:
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return {"n": 0}
    qs = np.percentile(values, [10, 20, 50, 80, 90])
    return {"n": int(len(values)), "min": float(values.min()), "p10": float(qs[0]), "p20": float(qs[1]),
            "median": float(qs[2]), "p80": float(qs[3]), "p90": float(qs[4]), "max": float(values.max()),
            "mean": float(values.mean())}


def s_values(records: Sequence[FrameRecord], variant: str, key: str) -> np.ndarray:
    """Every value of one fusion diagnostic (``S``, ``X``, overlap ratio) over senders (and channels)."""
    values = []
    for r in records:
        for info in r.infos.get(variant, []):
            value = info.get(key)
            if value is None:
                continue
            values.extend(np.ravel(np.asarray(value, dtype=float)).tolist())
    return np.asarray(values, dtype=float)


def s_distribution(records: Sequence[FrameRecord], run: ExperimentRun, fusion_cfg: FusionConfig) -> dict:
    """Distribution of S and X under both readings of S, and which branch of X it falls in."""
    out = {}
    # The weights that run `coff` only: the CoFF-trained column has its own feature scale.
    coff_key = next(v.weights for v in run.variants if v.name == "coff")
    for variant in [v for v in run.variants if v.method == "coff" and v.group in ("main", "s_mode")
                    and v.weights == coff_key]:
        s = s_values(records, variant.name, "s")
        if len(s) == 0:
            continue
        t1, t2 = variant.fusion.t1, variant.fusion.t2
        out[variant.fusion.s_mode] = {
            "variant": variant.name, "S": _percentiles(s),
            "X": _percentiles(s_values(records, variant.name, "x")),
            "overlap_fraction": _percentiles(s_values(records, variant.name, "overlap_fraction")),
            "branch_share": {"S<t1": _finite(np.mean(s < t1)) if len(s) else None,
                             "t1<=S<t2": _finite(np.mean((s >= t1) & (s < t2))) if len(s) else None,
                             "S>=t2": _finite(np.mean(s >= t2)) if len(s) else None},
            "t1": t1, "t2": t2,
        }
    return out


def bandwidth_summary(records: Sequence[FrameRecord], main: dict) -> dict:
    """Mean bytes per frame per method, per encoding, and whether each fits the 2.7 Mbit budget."""
    def mean_of(key: str) -> float:
        values = [r.payload_bytes.get(key, 0) for r in records]
        return float(np.mean(values)) if values else 0.0

    feature_key = "wire" if any("wire" in r.payload_bytes for r in records) else "sparse16"
    per_method = {"ego": 0.0, "late": mean_of("late"), "early": mean_of("early")}
    for m in (*FEATURE_METHODS, TRAINED):
        if m in main:
            per_method[m] = mean_of(feature_key)
    encodings = {k: mean_of(k) for k in ("dense32", "dense16", "sparse32", "sparse16", "wire")
                 if any(k in r.payload_bytes for r in records)}
    senders = float(np.mean([r.payload_bytes.get("n_senders", 0) for r in records])) if records else 0.0

    def per_message(key: str) -> float:
        values = [r.payload_bytes.get(key, 0) / r.payload_bytes["n_senders"] for r in records
                  if r.payload_bytes.get("n_senders")]
        return float(np.mean(values)) if values else 0.0

    payload_key = {"late": "late", "early": "early", **{m: feature_key for m in per_method if m not in ("ego", "late", "early")}}
    per_sender = {m: (per_message(payload_key[m]) if m in payload_key else 0.0) for m in per_method}
    per_sender.update({f"map {k}": per_message(k) for k in encodings})
    return {
        "per_method": per_method, "feature_encoding": feature_key, "encodings": encodings,
        "per_sender_message": per_sender,
        "mean_senders_per_frame": senders, "budget_bytes_per_frame": bandwidth.LINK_BUDGET_BYTES,
        "fits_budget": {k: bandwidth.fits_link(v) for k, v in {**per_method, **encodings}.items()},
        "fits_budget_per_sender": {k: bandwidth.fits_link(v) for k, v in per_sender.items()},
    }


def protocol_block(records: Sequence[FrameRecord]) -> dict:
    """metrics.json ``counts``: frames, scenarios, LiDARs, senders and GT per scenario kind."""
    out = {}
    for kind in (*KINDS, "other"):
        rs = [r for r in records if r.kind == kind]
        if not rs and kind == "other":
            continue
        out[kind] = {"frames": len(rs), "scenarios": len({r.scenario for r in rs}),
                     "lidar": sorted({r.lidar for r in rs if r.lidar}),
                     "senders": {str(n): sum(r.n_senders == n for r in rs) for n in sorted({r.n_senders for r in rs})},
                     **{k: int(sum(r.gt_stats[k] for r in rs)) for k in ("in_range", "counted", "excluded_few_points", "near", "far")}}
    out["all"] = {"frames": len(records),
                  "senders": {str(n): sum(r.n_senders == n for r in records) for n in sorted({r.n_senders for r in records})},
                  **{k: int(sum(r.gt_stats[k] for r in records))
                                              for k in ("in_range", "counted", "excluded_few_points", "near", "far")}}
    return out


RECEIVER_MIN_POINTS = 5  # the single-vehicle target counts cars with >= 5 points of the receiver's own


def receiver_visible(records: Sequence[FrameRecord], min_points: int = RECEIVER_MIN_POINTS,
                     iou_threshold: float = 0.5) -> list[FrameRecord]:
    """Records whose GT is only the cars the receiver itself sees with >= ``min_points`` points.

    Detections that match (BEV IoU >= ``iou_threshold``) one of the cars left out are dropped rather
    than counted as false positives, as KITTI's "don't care" regions are.
    """
    from coff.geometry.iou import bev_iou

    out = []
    for r in records:
        if r.gt_receiver_points is None or np.any(r.gt_receiver_points < 0):
            continue  # no per-agent visibility in the files: the filter is undefined
        keep = r.gt_receiver_points >= min_points
        left_out = r.gt_boxes[~keep]
        detections, ignored = {}, {}
        for name, d in r.detections.items():
            ignore = (bev_iou(d.boxes, left_out) >= iou_threshold).any(axis=1) if len(left_out) and len(d) \
                else np.zeros(len(d), dtype=bool)
            detections[name] = Detections(d.boxes[~ignore], d.scores[~ignore])
            if name in r.ignored:
                ignored[name] = r.ignored[name][~ignore]
        out.append(dataclasses.replace(r, gt_boxes=r.gt_boxes[keep], gt_receiver_points=r.gt_receiver_points[keep],
                                       detections=detections, ignored=ignored))
    return out


def undefended_records(records: Sequence[FrameRecord]) -> list[FrameRecord]:
    """The records with each variant's detections as they were before the defence."""
    return [dataclasses.replace(r, detections={**r.detections, **r.undefended}, ignored={}) if r.undefended else r
            for r in records]


def channel_summary(records: Sequence[FrameRecord], main: Sequence[str], cfg: EvalConfig, context: dict | None) -> dict:
    """metrics.json ``channel``: the perturbation, the defence's work and cost, and the AP without it."""
    context = context or {}
    out: dict = {"perturbation": context.get("perturbation"), "defence": context.get("defence"), "methods": {}}
    plain = undefended_records(records)
    for m in main:
        rows = [r.defence[m] for r in records if m in r.defence]
        if not rows:
            continue
        senders = sum(r["senders"] for r in rows)
        out["methods"][m] = {
            "removed_boxes": int(sum(r["removed"] for r in rows)),
            "flagged_sender_share": _finite(sum(r["flagged"] for r in rows) / senders) if senders else None,
            "ms_per_sender": _finite(sum(r["ms"] for r in rows) / senders) if senders else None,
            "undefended": evaluate_records(plain, m, cfg)["all"],
        }
    targets = context.get("attack_targets") or {}
    for kind, name, iou in (("fake_boxes", "spoof_success", 0.3), ("erased_boxes", "erased_recall", cfg.iou_threshold)):
        boxes = targets.get(kind) or {}
        if boxes:
            out[name] = {m: {"defended": target_hit_rate(records, m, boxes, iou, cfg),
                             "undefended": target_hit_rate(plain, m, boxes, iou, cfg)} for m in main}
    return out


def target_hit_rate(records: Sequence[FrameRecord], variant: str, targets: dict, iou: float,
                    cfg: EvalConfig) -> float | None:
    """Share of the target boxes (frame key -> receiver-frame boxes) that a detection >= the confidence
    threshold overlaps with BEV IoU >= ``iou`` (a spoofed car that appears; an erased car still found)."""
    from coff.geometry.iou import bev_iou

    hit = total = 0
    for r in records:
        boxes = np.asarray(targets.get(f"{r.scenario}/{r.timestamp}", []), dtype=float).reshape(-1, 7)
        if not len(boxes) or variant not in r.detections:
            continue
        d = r.detections[variant]
        shown = d.boxes[d.scores >= cfg.score_threshold]
        total += len(boxes)
        if len(shown):
            hit += int((bev_iou(boxes, shown) >= iou).any(axis=1).sum())
    return _finite(hit / total) if total else None


def _by_heading(records: Sequence[FrameRecord], main: Sequence[str], cfg: EvalConfig) -> dict:
    """AP / recall per bin of the senders' relative heading, for the methods that use senders."""
    from coff.eval.heading import ap_by_relative_heading  # heading.py builds on this module

    return {m: ap_by_relative_heading(records, m, cfg) for m in main if m != "ego"}


def summarize(run: ExperimentRun, cfg: EvalConfig, fusion_cfg: FusionConfig, context: dict | None = None) -> dict:
    """The metrics.json document (docs/report-format.md)."""
    records = run.records
    main = [v.name for v in run.variants if v.group == "main"]
    methods = {name: by_scenario(records, name, cfg) for name in main}
    from coff.eval import stats  # bootstrap intervals beside every ap / recall, paired AP differences

    intervals = stats.summary_intervals(records, main, cfg)
    methods = stats.with_intervals(methods, intervals["methods"])
    improvement = {}
    for scenario in SCENARIOS:
        for metric in ("recall", "precision", "ap"):
            for b in (*BINS, "all"):
                improvement.setdefault(scenario, {}).setdefault(b, {})[metric] = improvement_pct(
                    methods["coff"][scenario][b][metric], methods["fcooper"][scenario][b][metric])
    thresholds = {name: {f"{t:g}": evaluate_records(records, name, cfg, t)
                         for t in (cfg.low_score_threshold, cfg.score_threshold)} for name in main}
    edges = distance_edges(run.grid, cfg)
    ranges, by_dist = {}, {}
    for name in main:
        by_dist[name] = recall_by_distance(records, name, cfg, edges)
        ranges[name] = effective_range(detected_ranges(records, name, cfg), by_dist[name])
    cdf = {name: {b: _percentiles(v) for b, v in per_frame_improvement(records, name, cfg).items()}
           for name in main if name != "ego"}
    gain = {name: {b: _percentiles(v) for b, v in per_frame_gain_points(records, name, cfg).items()}
            for name in main if name != "ego"}
    senders = {}
    for n in sorted({v.n_senders for v in run.variants if v.group == "senders"}):
        subset = [r for r in records if r.n_senders >= n]
        senders[str(n)] = {"frames": len(subset), "ego": evaluate_records(subset, "ego", cfg),
                           **{m: evaluate_records(subset, f"{m}_s{n}", cfg) for m in ("fcooper", "coff")}}
    sensitivity = {group: {v.label: evaluate_records(records, v.name, cfg)
                           for v in run.variants if v.group == group} for group in ("y", "x")}
    if sensitivity["x"]:
        sensitivity["x"]["paper constants"] = methods["coff"]["all"]
    s_modes = {v.label: evaluate_records(records, v.name, cfg) for v in run.variants if v.group == "s_mode"}
    s_modes[f"s_mode={fusion_cfg.s_mode} (default)"] = methods["coff"]["all"]
    bw = bandwidth_summary(records, main)
    return {
        "config": {**(context or {}), "eval": cfg.to_dict(), "fusion": fusion_cfg.to_dict(),
                   "iou_threshold": cfg.iou_threshold, "score_threshold": cfg.score_threshold,
                   "ap": "all-point VOC interpolation over all scores >= cache_score_threshold, "
                         "detections sorted across the whole split",
                   "seconds": round(run.seconds, 1), "notes": run.notes},
        "counts": protocol_block(records),
        "methods": methods,
        "opencood_frame_order_ap": {m: _finite(metrics.frame_order_ap(metric_frames(records, m), cfg.iou_threshold,
                                                                      cfg.iou)) for m in main},
        "significance": intervals["significance"],
        "channel": channel_summary(records, main, cfg, context),
        "by_relative_heading": _by_heading(records, main, cfg),
        "ego_receiver_visible": {"min_receiver_points": RECEIVER_MIN_POINTS,
                                 **by_scenario(receiver_visible(records), "ego", cfg)},
        "improvement_coff_over_fcooper_pct": improvement,
        "bandwidth_bytes": bw["per_method"],
        "bandwidth": bw,
        "thresholds": thresholds,
        "per_frame_improvement_over_ego_pct": cdf,
        "per_frame_gain_over_ego_points": gain,
        "detection_range": ranges,
        "by_distance": by_dist,
        "senders": senders,
        "sensitivity": sensitivity,
        "s_mode": s_modes,
        "s_distribution": s_distribution(records, run, fusion_cfg),
    }


# ----------------------------------------------------------------------------- datasets

def read_lidars(root: Path, split: str, scenarios: Iterable[str]) -> dict[str, str]:
    """Scenario -> LiDAR model name from each data_protocol.yaml (empty when not recorded)."""
    out = {}
    for scenario in scenarios:
        found = _find_key(read_protocol(root, split, scenario), "lidar")
        out[scenario] = found.get("name", "") if isinstance(found, dict) else str(found or "")
    return out


def _find_key(doc, key: str):
    if isinstance(doc, dict):
        if key in doc:
            return doc[key]
        for value in doc.values():
            found = _find_key(value, key)
            if found is not None:
                return found
    return None


def dataset_frames(dataset) -> Iterable[CoopFrame]:
    """Every frame of an OPV2VDataset in order."""
    for i in range(len(dataset)):
        yield dataset[i]


# ----------------------------------------------------------------------------- demo data

# The paper's three rows; each row gets scenarios with 1, 2 and 3 senders.
DEMO_ROWS = (("multilane", "hdl64"), ("intersection", "vlp16"), ("parking", "vlp16"))


def make_demo_data(root: Path, split: str = "test", seed: int = 2021, scenarios_per_row: int = 3,
                   frames: int = 3, progress: bool = True) -> list[str]:
    """Simulate the demo set (fixed seed) into an OPV2V folder; scenarios already there are kept."""
    from coff.data.opv2v import write_frame, write_protocol
    from coff.sim.simulate import SimConfig, simulate_scenario

    configs = [SimConfig(scenario=kind, lidar=lidar, n_senders=1 + k % 3, n_frames=frames, seed=seed, index=k,
                         split=split) for kind, lidar in DEMO_ROWS for k in range(scenarios_per_row)]
    names = []
    bar = tqdm(total=len(configs) * frames, desc="simulate demo set", disable=not progress, unit="frame")
    for sim in configs:
        names.append(sim.name)
        if read_protocol(root, split, sim.name).get("config") == sim.settings()["config"] \
                and any((Path(root) / split / sim.name).glob("coff_gt_*.yaml")):  # older coff wrote no GT file
            bar.update(frames)  # same settings already on disk: the seed makes it the same data
            continue
        for frame in simulate_scenario(sim):
            write_frame(root, split, frame)
            bar.update(1)
        write_protocol(root, split, sim.name, sim.settings())
    bar.close()
    return names
