"""Matching detections to ground truth, and precision / recall / AP over a split (pure numpy).

Definitions (all boxes in the receiver's frame; the caller filters ground truth first, e.g.
with :func:`gt_filter`):

* **Matching** (:func:`match_frame`), per frame, greedy by score: detections are visited by
  descending score (equal scores keep their original order: stable sort); each one takes the
  still-unmatched GT box with the highest IoU >= ``iou_threshold`` (equal IoUs: the lowest GT
  index).  Each GT is matched at most once.  Note: this differs slightly from PASCAL VOC, where a
  detection whose best GT is already taken becomes a false positive even if another GT overlaps it.
* **Score threshold** is inclusive (``score >= threshold``).  Because matching visits higher
  scores first, matching once over all detections and then keeping those above a threshold
  gives exactly the matches that matching only the kept detections would give, so one matching
  pass serves every threshold.
* **precision** = TP / (TP + FP) and **recall** = TP / GT at the score threshold.
* **AP**: all-point interpolated (VOC 2010+) area under the precision/recall curve, with the
  detections of the WHOLE split sorted by score together.  Detections with equal scores form one
  threshold: the curve gets one point after the whole tie group, so AP does not depend on the
  order of tied detections.  OpenCOOD's ``calculate_ap`` by default (without
  ``--global_sort_detections``) instead concatenates the frames' score-sorted lists in frame order:
  a frame's low-score false positives then come before the next frame's high-score true
  positives, so the curve is not a precision/recall curve of any threshold and its AP depends on
  the order of the frames.  It does not inflate AP, it mostly deflates it: on the 27-frame demo
  set (``coff demo``, detections down to score 0.05) frame order gave 0.274 against the global
  0.628 for F-Cooper, and 0.126 against 0.339 for ego.
  :func:`frame_order_ap` computes it, so coff's numbers can be put beside OpenCOOD's.
* **Distance bins** (``[lo, hi)`` metres of BEV distance from the receiver origin): matching is
  done once over all boxes, then counted per bin.  A GT belongs to the bin of its centre; a
  detection to the bin of its own centre (KITTI-style range evaluation).  In a bin, TP and FP
  count the bin's detections, GT counts the bin's GT boxes and recall = (bin GT matched by a
  detection above the threshold) / GT; this equals TP / GT except for the rare match that
  straddles a bin edge, and keeps recall <= 1.  Every bin's value is reported as ``gt_matched``.
* **Ignored detections** (``FrameEval.pred_ignore``, e.g. KITTI's DontCare regions, see
  :func:`coff.geometry.camera.dontcare_ignored`): matching is unchanged (ignored detections take
  part in it, in score order); afterwards an ignored detection that matched no GT is dropped from
  every count, curve and bin -- neither TP nor FP -- while one that matched a GT stays a TP (the
  KITTI devkit's rule for DontCare).  The dropping happens in :func:`match_split`, so everything
  built on its :class:`SplitMatches` (:func:`evaluate`, :func:`pr_curve`, :func:`by_distance`,
  :func:`per_frame_recall`, :mod:`coff.eval.stats`) respects it; :func:`match_frame` itself
  returns every detection.
* **Empty cases**: no GT -> recall and AP are NaN (precision stays defined if there are
  detections: all are FP); no detections -> precision NaN, recall 0 and AP 0 (NaN if no GT either).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal, Mapping, Sequence

import numpy as np

from coff.data.types import Detections
from coff.geometry.boxes import check_boxes
from coff.geometry.grid import BEVGrid
from coff.geometry.iou import bev_iou, iou_3d

IouKind = Literal["bev", "3d"]
DistanceRange = tuple[float, float]
DEFAULT_BINS: dict[str, DistanceRange] = {"near": (0.0, 20.0), "far": (20.0, math.inf)}
ALL_RANGE: DistanceRange = (0.0, math.inf)


@dataclass
class FrameEval:
    """One frame to evaluate: detections and (already filtered) GT, all in the receiver frame."""

    pred_boxes: np.ndarray  # (N, 7)
    pred_scores: np.ndarray  # (N,)
    gt_boxes: np.ndarray  # (M, 7)
    pred_ignore: np.ndarray | None = None  # (N,) bool: dropped unless matched (see module docstring); None = none

    def __post_init__(self):
        self.pred_boxes = check_boxes(np.asarray(self.pred_boxes, dtype=np.float64).reshape(-1, 7))
        self.pred_scores = np.asarray(self.pred_scores, dtype=np.float64).reshape(-1)
        self.gt_boxes = check_boxes(np.asarray(self.gt_boxes, dtype=np.float64).reshape(-1, 7))
        if len(self.pred_scores) != len(self.pred_boxes):
            raise ValueError(f"FrameEval: {len(self.pred_scores)} scores for {len(self.pred_boxes)} boxes")
        if self.pred_ignore is not None:
            ignore = np.asarray(self.pred_ignore)
            if ignore.size == 0:
                ignore = ignore.astype(bool)
            if ignore.dtype != np.bool_:
                raise ValueError(f"FrameEval: pred_ignore must be bool, got {ignore.dtype}")
            self.pred_ignore = ignore.reshape(-1)
            if len(self.pred_ignore) != len(self.pred_scores):
                raise ValueError(f"FrameEval: {len(self.pred_ignore)} ignore flags for {len(self.pred_scores)} boxes")

    @classmethod
    def from_detections(cls, detections: Detections, gt_boxes: np.ndarray,
                        pred_ignore: np.ndarray | None = None) -> "FrameEval":
        """Build from a :class:`coff.data.types.Detections` and the frame's filtered GT boxes."""
        return cls(detections.boxes, detections.scores, gt_boxes, pred_ignore)


@dataclass
class FrameMatch:
    """Result of :func:`match_frame`, indexed like the inputs (not like the score order)."""

    is_tp: np.ndarray  # (N,) bool
    pred_gt: np.ndarray  # (N,) int64 index of the GT a detection matched, -1 if none
    pred_iou: np.ndarray  # (N,) IoU with the matched GT, 0 for false positives
    gt_matched: np.ndarray  # (M,) bool
    gt_pred: np.ndarray  # (M,) int64 index of the detection that matched a GT, -1 if none


def _iou_fn(iou: str):
    if iou == "bev":
        return bev_iou
    if iou == "3d":
        return iou_3d
    raise ValueError(f"iou must be 'bev' or '3d', got {iou!r}")


# A report matches the same frame many times over (per scenario, bin, threshold, heading, interval):
# the matches of recent frames, keyed by their content, so a repeat costs a hash, not the rotated IoUs
_MATCH_CACHE: OrderedDict[bytes, FrameMatch] = OrderedDict()
MATCH_CACHE_SIZE = 20_000


def match_frame(pred_boxes: np.ndarray, pred_scores: np.ndarray, gt_boxes: np.ndarray,
                iou_threshold: float = 0.5, iou: IouKind = "bev") -> FrameMatch:
    """Greedy score-ordered matching of one frame's detections to its GT (see module docstring).

    The result is shared with later calls on equal inputs: read it, do not write into it."""
    frame = FrameEval(pred_boxes, pred_scores, gt_boxes)
    key = b"".join((f"{len(frame.pred_scores)},{len(frame.gt_boxes)},{float(iou_threshold)!r},{iou};".encode(),
                    frame.pred_boxes.tobytes(), frame.pred_scores.tobytes(), frame.gt_boxes.tobytes()))
    if key in _MATCH_CACHE:
        _MATCH_CACHE.move_to_end(key)
        return _MATCH_CACHE[key]
    result = _match(frame, iou_threshold, iou)
    _MATCH_CACHE[key] = result
    if len(_MATCH_CACHE) > MATCH_CACHE_SIZE:
        _MATCH_CACHE.popitem(last=False)
    return result


def _match(frame: FrameEval, iou_threshold: float, iou: str) -> FrameMatch:
    n, m = len(frame.pred_scores), len(frame.gt_boxes)
    result = FrameMatch(np.zeros(n, bool), np.full(n, -1, np.int64), np.zeros(n),
                        np.zeros(m, bool), np.full(m, -1, np.int64))
    if n == 0 or m == 0:
        return result
    ious = _iou_fn(iou)(frame.pred_boxes, frame.gt_boxes)  # (N, M)
    for det in np.argsort(-frame.pred_scores, kind="stable"):
        candidates = np.where(result.gt_matched, -1.0, ious[det])
        gt = int(np.argmax(candidates))  # first maximum: lowest GT index on equal IoU
        if candidates[gt] >= iou_threshold:
            result.is_tp[det], result.pred_gt[det], result.pred_iou[det] = True, gt, ious[det, gt]
            result.gt_matched[gt], result.gt_pred[gt] = True, det
    return result


@dataclass
class SplitMatches:
    """Every counted detection and GT box of a split after per-frame matching, flattened across frames.

    Detections flagged ``pred_ignore`` that matched no GT are not in the ``det_*`` arrays.
    """

    det_score: np.ndarray  # (D,)
    det_tp: np.ndarray  # (D,) bool
    det_dist: np.ndarray  # (D,) BEV distance of the detection's centre from the receiver
    det_frame: np.ndarray  # (D,) int64 frame index
    gt_dist: np.ndarray  # (G,)
    gt_frame: np.ndarray  # (G,) int64
    gt_match_score: np.ndarray  # (G,) score of the detection that matched it, -inf if none
    n_frames: int
    iou_threshold: float
    iou: str


def _bev_distance(boxes: np.ndarray) -> np.ndarray:
    return np.hypot(boxes[:, 0], boxes[:, 1])


def match_split(frames: Sequence[FrameEval], iou_threshold: float = 0.5, iou: IouKind = "bev") -> SplitMatches:
    """Match every frame once; the result feeds :func:`evaluate`, :func:`pr_curve` and friends."""
    columns: dict[str, list[np.ndarray]] = {k: [np.zeros(0)] for k in
                                            ("score", "tp", "det_dist", "det_frame", "gt_dist", "gt_frame", "gt_score")}
    for index, frame in enumerate(frames):
        match = match_frame(frame.pred_boxes, frame.pred_scores, frame.gt_boxes, iou_threshold, iou)
        match_score = np.full(len(frame.gt_boxes), -np.inf)
        match_score[match.gt_matched] = frame.pred_scores[match.gt_pred[match.gt_matched]]
        # an ignored detection counts only if it matched a GT (then as a TP)
        kept = slice(None) if frame.pred_ignore is None else (match.is_tp | ~frame.pred_ignore)
        for key, value in (("score", frame.pred_scores[kept]), ("tp", match.is_tp[kept]),
                           ("det_dist", _bev_distance(frame.pred_boxes[kept])),
                           ("det_frame", np.full(len(frame.pred_scores[kept]), index)),
                           ("gt_dist", _bev_distance(frame.gt_boxes)),
                           ("gt_frame", np.full(len(frame.gt_boxes), index)), ("gt_score", match_score)):
            columns[key].append(value)
    col = {k: np.concatenate(v) for k, v in columns.items()}
    return SplitMatches(col["score"].astype(np.float64), col["tp"].astype(bool), col["det_dist"],
                        col["det_frame"].astype(np.int64), col["gt_dist"], col["gt_frame"].astype(np.int64),
                        col["gt_score"], len(frames), float(iou_threshold), iou)


def _as_matches(frames: Sequence[FrameEval] | SplitMatches, iou_threshold: float, iou: str) -> SplitMatches:
    """Accept pre-computed matches (checked for the same settings) or frames to match now."""
    if isinstance(frames, SplitMatches):
        if frames.iou_threshold != iou_threshold or frames.iou != iou:
            raise ValueError(f"matches were made at IoU {frames.iou_threshold} ({frames.iou}), "
                             f"asked for {iou_threshold} ({iou})")
        return frames
    return match_split(frames, iou_threshold, iou)


def _in_range(dist: np.ndarray, distance_range: DistanceRange) -> np.ndarray:
    lo, hi = distance_range
    return (dist >= lo) & (dist < hi)


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else math.nan


def _voc_ap(precision: np.ndarray, recall: np.ndarray) -> float:
    """All-point interpolated AP from curve points ordered by increasing recall."""
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]  # precision envelope: max to the right
    steps = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def frame_order_ap(frames: Sequence[FrameEval] | SplitMatches, iou_threshold: float = 0.5,
                   iou: IouKind = "bev") -> float:
    """AP as OpenCOOD's default ``calculate_ap`` computes it: per-frame score order, frames concatenated.

    For comparison with published OpenCOOD numbers only; coff reports the global AP of :func:`evaluate`.
    """
    matches = _as_matches(frames, iou_threshold, iou)
    n_gt = len(matches.gt_dist)
    if n_gt == 0:
        return math.nan
    order = np.lexsort((-matches.det_score, matches.det_frame))  # frame by frame, by score within one
    tp = np.cumsum(matches.det_tp[order])
    fp = np.cumsum(~matches.det_tp[order])
    return _voc_ap(tp / np.maximum(tp + fp, 1), tp / n_gt) if len(order) else 0.0


def _curve(matches: SplitMatches, distance_range: DistanceRange) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(precision, recall, thresholds, n_gt) at every distinct score of the range's detections."""
    in_bin = _in_range(matches.det_dist, distance_range)
    scores, tp = matches.det_score[in_bin], matches.det_tp[in_bin]
    gt_scores = matches.gt_match_score[_in_range(matches.gt_dist, distance_range)]
    order = np.argsort(-scores, kind="stable")
    scores, tp = scores[order], tp[order]
    # one curve point per tie group: the last detection of each run of equal scores
    group_end = np.r_[np.nonzero(np.diff(scores))[0], len(scores) - 1] if len(scores) else np.zeros(0, np.int64)
    thresholds = scores[group_end]
    tp_cum = np.cumsum(tp)[group_end]
    precision = tp_cum / (group_end + 1)
    # recall counts the range's GT matched at score >= threshold (see module docstring)
    matched_sorted = np.sort(gt_scores[np.isfinite(gt_scores)])
    gt_hit = len(matched_sorted) - np.searchsorted(matched_sorted, thresholds, side="left")
    recall = gt_hit / len(gt_scores) if len(gt_scores) else np.full(len(thresholds), np.nan)
    return precision.astype(np.float64), recall.astype(np.float64), thresholds, len(gt_scores)


def _range_metrics(matches: SplitMatches, score_threshold: float, distance_range: DistanceRange) -> dict:
    """precision / recall / AP / counts of one distance range at one score threshold."""
    dets = _in_range(matches.det_dist, distance_range) & (matches.det_score >= score_threshold)
    gts = _in_range(matches.gt_dist, distance_range)
    tp = int(np.sum(matches.det_tp & dets))
    fp = int(np.sum(dets)) - tp
    gt = int(np.sum(gts))
    gt_matched = int(np.sum(gts & (matches.gt_match_score >= score_threshold)))
    precision, recall, _, _ = _curve(matches, distance_range)
    if gt == 0:
        ap = math.nan
    elif len(precision) == 0:
        ap = 0.0
    else:
        ap = _voc_ap(precision, recall)
    return {"precision": _ratio(tp, tp + fp), "recall": _ratio(gt_matched, gt), "ap": ap,
            "tp": tp, "fp": fp, "gt": gt, "gt_matched": gt_matched}


def _named_bins(bins: Mapping[str, DistanceRange] | Sequence[DistanceRange]) -> dict[str, DistanceRange]:
    """A {name: (lo, hi)} mapping, or (lo, hi) pairs named like '0-20' / '20-inf'."""
    if isinstance(bins, Mapping):
        return {str(k): (float(v[0]), float(v[1])) for k, v in bins.items()}
    return {f"{lo:g}-{hi:g}": (float(lo), float(hi)) for lo, hi in bins}


def evaluate(frames: Sequence[FrameEval] | SplitMatches, iou_threshold: float = 0.5, score_threshold: float = 0.5,
             bins: Mapping[str, DistanceRange] | Sequence[DistanceRange] = DEFAULT_BINS,
             iou: IouKind = "bev") -> dict[str, dict]:
    """{"all" and each bin name: {precision, recall, ap, tp, fp, gt, gt_matched}} over a split."""
    matches = _as_matches(frames, iou_threshold, iou)
    out = {"all": _range_metrics(matches, score_threshold, ALL_RANGE)}
    for name, distance_range in _named_bins(bins).items():
        out[name] = _range_metrics(matches, score_threshold, distance_range)
    return out


def pr_curve(frames: Sequence[FrameEval] | SplitMatches, iou_threshold: float = 0.5, iou: IouKind = "bev",
             distance_range: DistanceRange = ALL_RANGE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(precision, recall, thresholds) at every distinct detection score, thresholds descending."""
    precision, recall, thresholds, _ = _curve(_as_matches(frames, iou_threshold, iou), distance_range)
    return precision, recall, thresholds


def per_frame_recall(frames: Sequence[FrameEval] | SplitMatches, iou_threshold: float = 0.5,
                     score_threshold: float = 0.5, iou: IouKind = "bev",
                     distance_range: DistanceRange = ALL_RANGE) -> np.ndarray:
    """(F,) recall of each frame in a distance range (NaN for frames without GT there)."""
    matches = _as_matches(frames, iou_threshold, iou)
    gts = _in_range(matches.gt_dist, distance_range)
    gt_count = np.bincount(matches.gt_frame[gts], minlength=matches.n_frames)
    hit = gts & (matches.gt_match_score >= score_threshold)
    hit_count = np.bincount(matches.gt_frame[hit], minlength=matches.n_frames)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(gt_count > 0, hit_count / np.maximum(gt_count, 1), np.nan)


def by_distance(frames: Sequence[FrameEval] | SplitMatches, edges: Sequence[float] = (0, 10, 20, 30, 40, 50, 60, 70, 80),
                iou_threshold: float = 0.5, score_threshold: float = 0.5, iou: IouKind = "bev") -> dict[str, np.ndarray]:
    """Metrics per distance bin ``[edges[k], edges[k+1])``: arrays keyed like :func:`evaluate`'s."""
    matches = _as_matches(frames, iou_threshold, iou)
    edges = np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or len(edges) < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"by_distance: edges must be increasing with at least 2 values, got {edges}")
    rows = [_range_metrics(matches, score_threshold, (lo, hi)) for lo, hi in zip(edges[:-1], edges[1:])]
    out = {key: np.array([row[key] for row in rows]) for key in rows[0]}
    out["edges"] = edges
    out["centres"] = 0.5 * (edges[:-1] + edges[1:])
    return out


def gt_filter(gt_boxes: np.ndarray, points_any_agent: np.ndarray, grid: BEVGrid, min_points: int = 1) -> np.ndarray:
    """(M,) mask of GT boxes inside the receiver's BEV range with >= ``min_points`` points in any agent.

    ``min_points=0`` keeps every in-range car (visible or not).
    """
    gt_boxes = check_boxes(np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7))
    points_any_agent = np.asarray(points_any_agent).reshape(-1)
    if len(points_any_agent) != len(gt_boxes):
        raise ValueError(f"gt_filter: {len(points_any_agent)} point counts for {len(gt_boxes)} boxes")
    return grid.contains(gt_boxes[:, :2]) & (points_any_agent >= min_points)


@dataclass
class BoxAgreement:
    """How well candidate detections reproduce reference ones (per matched reference box)."""

    ref: int  # reference boxes compared (score >= the threshold, inside the region)
    centre_m: np.ndarray  # (matched,) centre distance, m
    yaw_deg: np.ndarray  # (matched,) |yaw difference| modulo 180 (a box and its half-turn are one rectangle)
    score: np.ndarray  # (matched,) |score difference|

    @property
    def matched(self) -> int:
        return len(self.centre_m)


def box_agreement(ref: Detections, cand: Detections, region: np.ndarray | None = None, min_score: float = 0.5,
                  iou_threshold: float = 0.5) -> BoxAgreement:
    """Match the reference boxes (score >= ``min_score``, ``region`` mask over ``ref``) with ``cand``
    as if they were GT (greedy, by candidate score) and measure the matched pairs' differences."""
    keep = ref.scores >= min_score
    if region is not None:
        keep &= region
    rb, rs = ref.boxes[keep], ref.scores[keep]
    hit_of = match_frame(cand.boxes, cand.scores, rb, iou_threshold=iou_threshold).gt_pred
    hit = hit_of >= 0
    cb, cs = cand.boxes[hit_of[hit]], cand.scores[hit_of[hit]]
    yaw = np.degrees(rb[hit, 6] - cb[:, 6])
    return BoxAgreement(int(len(rb)), np.hypot(*(rb[hit, :2] - cb[:, :2]).T),
                        np.abs((yaw + 90.0) % 180.0 - 90.0), np.abs(rs[hit] - cs))
