"""The vocabulary every evaluation step shares: its config, what one frame leaves behind, and its metrics.

A frame's journey ends in a :class:`FrameRecord`: the GT that counts and every variant's
detections, cached once, so that each summary (:mod:`coff.eval.summaries`, :mod:`coff.eval.stats`,
:mod:`coff.eval.heading`) is computed from the records and never reruns a detector.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from coff.data.types import CoopFrame, Detections
from coff.eval import metrics
from coff.fusion.config import FusionConfig
from coff.geometry.conventions import NEAR_FAR_SPLIT_M
from coff.geometry.grid import EVAL_REGIONS, BEVGrid

KINDS = ("multilane", "intersection", "parking")  # the paper's three table rows
SCENARIOS = (*KINDS, "all")
BINS = ("near", "far")
GT_RULES = ("coff", "opencood")
PROTOCOLS = ("per-method", "paper", "broadcast")  # which weights run each method (coff/eval/protocols.py)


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
    # where GT and detections are scored (coff.geometry.grid.EVAL_REGIONS): "grid" = the receiver's whole
    # grid (360 degrees); "paper" = the CoFF paper's KITTI front crop, x in [0, 70.4] m, y in [-40, 40] m
    region: str = "grid"
    sensitivity: bool = True  # CoFF with Y = 1..5 and X constants scaled
    senders_study: bool = True  # 1, 2, 3 senders
    y_values: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    x_scales: tuple[float, ...] = (0.5, 1.5)  # each X constant multiplied by these, one at a time
    showcase_per_kind: int = 1  # frames per scenario kind drawn as BEV panels and heatmaps
    range_bin_m: float = 5.0  # width of the by-distance bins
    bootstrap: int = 1000  # frame resamples for the 95 % intervals (coff.eval.stats); 0 = no intervals
    bootstrap_seed: int = 0
    # what a map sender puts on the wire (coff.v2v.share.MessageConfig spec, e.g. "sparse8,select=0.3:2"):
    # "" fuses the sender maps as computed; a spec fuses what the receiver decodes from a real message
    message: str = ""
    # the link model (coff.v2v.link): the senders' messages share one channel of this rate; those arriving
    # after link_budget_ms from capture, or lost, are not fused (None: no link model; needs ``message``)
    link_mbps: float | None = None
    link_delay_ms: float = 0.0
    link_loss: float = 0.0
    link_budget_ms: float = 60.0
    bins: dict[str, tuple[float, float]] = field(init=False)  # {"near": (0, 20), "far": (20, inf)}

    def __post_init__(self):
        if self.iou not in ("bev", "3d"):
            raise ValueError(f"EvalConfig.iou must be 'bev' or '3d', got {self.iou!r}")
        if self.min_points < 0:
            raise ValueError("EvalConfig.min_points must be >= 0")
        if self.region not in EVAL_REGIONS:
            raise ValueError(f"EvalConfig.region must be one of {tuple(EVAL_REGIONS)}, got {self.region!r}")
        if self.gt_rule not in GT_RULES:
            raise ValueError(f"EvalConfig.gt_rule must be one of {GT_RULES}, got {self.gt_rule!r}")
        self.y_values = tuple(float(v) for v in self.y_values)
        self.x_scales = tuple(float(v) for v in self.x_scales)
        self.bins = {"near": (0.0, float(self.near_far_m)), "far": (float(self.near_far_m), math.inf)}
        if self.link_mbps is not None:
            self.message = self.message or "sparse16,zstd"  # a link carries real messages: the default one
            if not self.link_budget_ms > 0:
                raise ValueError(f"EvalConfig.link_budget_ms must be > 0, got {self.link_budget_ms!r}")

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
class DefenceRecord:
    """What the receiver's defence did to one variant's boxes in one frame (coff.eval.receiver_defence)."""

    removed: int = 0  # boxes the free-space check removed
    flagged: int = 0  # senders found implausible: refuted boxes, a too dense map or the gate (<= senders)
    senders: int = 0  # senders checked, the gated ones included
    ms: float = 0.0  # the receiver's time: gate, rays and overlaps, box check
    dense: int = 0  # senders whose map the density check dropped
    gated: int = 0  # senders the agreement gate dropped
    corrected: int = 0  # senders whose claimed pose the gate refitted on the cars both see (kept)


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
    link: dict[str, int] = field(default_factory=dict)  # with a link model: messages, late, lost this frame
    sender_yaw_deg: list[float] = field(default_factory=list)  # each used sender's heading relative to the receiver
    gt_receiver_points: np.ndarray | None = None  # (M,) receiver's own points on each counted GT box
    gt_in_sender_map: np.ndarray | None = None  # (M,) bool: a used sender sees the car inside its own grid
    ignored: dict[str, np.ndarray] = field(default_factory=dict)  # variant -> (N,) in a DontCare region (KITTI)
    undefended: dict[str, Detections] = field(default_factory=dict)  # variant -> detections before the box filter
    defence: dict[str, DefenceRecord] = field(default_factory=dict)  # variant -> what the defence did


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


def scenario_kind(name: str) -> str:
    """Scenario folder name -> table row (``intersection_7_000`` -> ``intersection``)."""
    head = name.split("_", 1)[0].lower()
    if head in KINDS:
        return head
    return next((k for k in KINDS if k in name.lower()), "other")


# ----------------------------------------------------------------------------- metrics of records

def finite(value) -> float | None:
    """NaN / inf -> None so the JSON has null, numpy scalars -> float."""
    value = float(value)
    return value if math.isfinite(value) else None


def metric_frames(records: Sequence[FrameRecord], variant: str) -> list:
    """The records that have ``variant`` as the metrics module's per-frame inputs."""
    return [metrics.FrameEval(r.detections[variant].boxes, r.detections[variant].scores, r.gt_boxes,
                              pred_ignore=r.ignored.get(variant))
            for r in records if variant in r.detections]


def _block(result: dict) -> dict:
    return {k: (finite(result[k]) if k in ("precision", "recall", "ap") else int(result[k]))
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
