"""95 % bootstrap intervals on AP and recall (frames resampled), and paired differences between methods.

How an interval is computed (pure numpy):

1. **Match once.**  Each variant's frames go through :func:`coff.eval.metrics.match_split` exactly
   as :func:`coff.eval.metrics.evaluate` does (same IoU, same greedy matching); the detections are
   then sorted by score ONCE (``argsort(-score, kind="stable")``, the tie rule of metrics.py).  A
   scenario subset or a near / far bin is a mask on that fixed order, which keeps the order
   metrics.py would give the subset on its own.
2. **A resample is a weight per frame.**  ``B`` bootstrap resamples of the ``F`` frames (with
   replacement) are multinomial counts ``W`` of shape ``(B, F)`` drawn with
   ``np.random.default_rng(seed).multinomial(F, [1/F] * F, size=B)``; a frame drawn ``k`` times
   counts ``k`` times.  For every resample at once, as ``(B, N)`` matrix operations over chunks of
   about ``CHUNK_ELEMENTS`` resamples x detections (a few MB, so memory stays far below 1 GB, and
   the chunks stay in the CPU cache), the weighted cumulative detection / TP counts along the fixed
   order, read at the end of each tie group, give precision, and the weighted count of GT matched
   at score >= each group's threshold over the weighted GT total gives recall; AP is the same
   all-point VOC interpolation as metrics.py.  Only the tie groups that hold a TP or where a GT
   starts to count enter the curve (recall changes only there and the precision envelope peaks only
   there, so AP is unchanged, bit for bit).  A tie group whose detections all lie in frames drawn 0
   times is no point of that resample's curve (a GT matched across a bin edge then counts at the
   first drawn group after it), so each row equals ``metrics.evaluate`` on the resampled
   (duplicated) frames; with all weights 1 it equals ``metrics.evaluate`` on the frames themselves,
   exactly (both tested).  Recall at the score threshold (0.5) is the weighted count of GT matched
   at >= the threshold over the weighted GT total, per bin like metrics.py.
3. **Percentile interval.**  ``[2.5th, 97.5th]`` percentile of the ``B`` resampled values
   (``np.percentile`` of the finite values, linear interpolation; a resample without GT, whose AP / recall is
   undefined, is left out).  ``None`` where the value itself is undefined (no GT).
4. **Paired differences.**  Two variants on the same frames use the SAME weights in each resample;
   the interval is the percentile interval of ``AP_a - AP_b`` over the resamples, and ``significant``
   means that interval excludes 0.  Within :func:`summary_intervals` every scenario subset (and
   ``all``) is resampled on its own, with the same seed, so a scenario's interval does not depend on
   which other scenarios exist.

Speed (measured on this machine, numpy on one core of a 2-core CPU shared with a training job):
:func:`summary_intervals` on a synthetic 300-frame split with 7 methods, 100 detections and 12 GT
per frame (30 000 detections per method; 4 scenario subsets x near / far / all, B = 1000, plus the
21 pairs x 4 scenarios) takes about 6.5-7.5 s, of which about 2 s is the matching and 4-5 s the
resampling (tests/eval/test_stats.py::test_300_frames_7_methods_well_under_a_minute).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from coff.eval import metrics
from coff.eval.metrics import ALL_RANGE, DistanceRange, FrameEval, SplitMatches
from coff.eval.records import BINS, KINDS, metric_frames

DEFAULT_RESAMPLES = 1000
DEFAULT_SEED = 0
LEVEL = 0.95
CHUNK_ELEMENTS = 1 << 18  # resamples x detections per chunk: small enough to stay in the CPU cache


# ----------------------------------------------------------------------------- matched, sorted once

@dataclass
class SortedMatches:
    """A split's matches (see :class:`coff.eval.metrics.SplitMatches`), detections in score order."""

    det_score: np.ndarray  # (D,) descending; equal scores keep their order in the split (stable)
    det_tp: np.ndarray  # (D,) bool
    det_frame: np.ndarray  # (D,) int64 frame index
    det_dist: np.ndarray  # (D,)
    gt_frame: np.ndarray  # (G,) int64
    gt_dist: np.ndarray  # (G,)
    gt_match_score: np.ndarray  # (G,) score of the detection that matched it, -inf if none
    n_frames: int


def sort_matches(matches: SplitMatches) -> SortedMatches:
    """Sort a split's detections by score once (stable, like metrics.py); GT keep their order."""
    order = np.argsort(-matches.det_score, kind="stable")
    return SortedMatches(matches.det_score[order], matches.det_tp[order], matches.det_frame[order],
                         matches.det_dist[order], matches.gt_frame, matches.gt_dist, matches.gt_match_score,
                         matches.n_frames)


def subset_frames(matches: SortedMatches, frames: Sequence[int]) -> SortedMatches:
    """Only the given frames (indices, taken in increasing order), renumbered 0..len-1."""
    frames = np.unique(np.asarray(frames, dtype=np.int64))
    lookup = np.full(matches.n_frames, -1, np.int64)
    lookup[frames] = np.arange(len(frames))
    det, gt = lookup[matches.det_frame] >= 0, lookup[matches.gt_frame] >= 0
    return SortedMatches(matches.det_score[det], matches.det_tp[det], lookup[matches.det_frame[det]],
                         matches.det_dist[det], lookup[matches.gt_frame[gt]], matches.gt_dist[gt],
                         matches.gt_match_score[gt], len(frames))


Matchable = Sequence[FrameEval] | SplitMatches | SortedMatches  # frames, or matches made from them


def _sorted(frames: Matchable, iou_threshold: float, iou: str) -> SortedMatches:
    if isinstance(frames, SortedMatches):
        return frames
    return sort_matches(metrics._as_matches(frames, iou_threshold, iou))


# ----------------------------------------------------------------------------- one bin, every resample

@dataclass
class _Bin:
    """What the weighted AP / recall of one distance range needs, in the fixed score order.

    The curve keeps only the *columns* that can matter: tie groups holding a true positive or where a
    matched GT starts to count (recall changes only there, and the precision envelope peaks only
    there), plus one *virtual* column per GT matched across the range's edge whose first group holds
    no detection of its own frame: in a resample that drops that group, the GT counts at the first
    drawn group after it, found per resample.
    """

    det_frame: np.ndarray  # (D,) frames of the range's detections, in score order
    col_end: np.ndarray  # (K,) last detection position of each column's tie group
    col_start: np.ndarray  # (K,) first detection position of each column's tie group
    col_tp: np.ndarray  # (K,) true positives up to the column's group end
    col_hit: np.ndarray  # (K,) matched GT counted at the column's threshold
    tp_frame: np.ndarray  # (P,) frames of the true positives, in score order
    hit_frame: np.ndarray  # (H,) frames of the range's matched GT, ordered by the first group counting them
    edge_start: np.ndarray  # (X,) first detection position of the first group of each edge-matched GT
    pos_end: np.ndarray  # (D,) end position of each detection's tie group
    pos_tp: np.ndarray  # (D,) true positives up to the end of each detection's group
    pos_hit: np.ndarray  # (D,) matched GT counted at each detection's group
    order: np.ndarray  # (K + X,) columns then virtual columns -> curve order
    gt_per_frame: np.ndarray  # (F,) int32 GT of the range per frame
    hit_per_frame: np.ndarray  # (F,) int32 GT of the range matched at score >= the score threshold


def _bin(matches: SortedMatches, distance_range: DistanceRange, score_threshold: float) -> _Bin:
    in_bin = metrics._in_range(matches.det_dist, distance_range)
    scores, tp, frame = matches.det_score[in_bin], matches.det_tp[in_bin], matches.det_frame[in_bin]
    n_det, n = len(scores), matches.n_frames
    # one curve point per tie group, as metrics._curve: the last detection of each run of equal scores
    group_end = np.r_[np.nonzero(np.diff(scores))[0], n_det - 1].astype(np.int64) if n_det else np.zeros(0, np.int64)
    group_start = np.r_[0, group_end[:-1] + 1].astype(np.int64) if n_det else np.zeros(0, np.int64)
    group_of = np.repeat(np.arange(len(group_end)), group_end - group_start + 1)  # (D,)
    thresholds = scores[group_end]
    gts = metrics._in_range(matches.gt_dist, distance_range)
    gt_score, gt_frame = matches.gt_match_score[gts], matches.gt_frame[gts]
    # a matched GT counts from the first group whose threshold is <= its match score (thresholds descend)
    first = np.searchsorted(-thresholds, -gt_score[np.isfinite(gt_score)], side="left")
    hit_frame = gt_frame[np.isfinite(gt_score)][first < len(group_end)]
    first = first[first < len(group_end)]
    by_group = np.argsort(first, kind="stable")
    first, hit_frame = first[by_group], hit_frame[by_group]
    hits_upto = np.searchsorted(first, np.arange(len(group_end)), side="right")  # (T,)
    tp_cum = np.cumsum(tp)
    cols = np.union1d(np.unique(group_of[tp]), first).astype(np.int64)
    # edge-matched GT whose first group has no detection of its frame (its detection is in another range)
    own = np.isin(first * n + hit_frame, group_of * n + frame)
    edge_group = first[~own]
    key = np.r_[2 * cols, 2 * edge_group + 1]
    return _Bin(frame, group_end[cols], group_start[cols], tp_cum[group_end[cols]], hits_upto[cols], frame[tp], hit_frame, group_start[edge_group], group_end[group_of],
                tp_cum[group_end[group_of]], hits_upto[group_of],
                np.argsort(key, kind="stable"),
                np.bincount(gt_frame, minlength=n).astype(np.int32),
                np.bincount(gt_frame[gt_score >= score_threshold], minlength=n).astype(np.int32))


def _cumsum0(values: np.ndarray) -> np.ndarray:
    """(b, n) -> (b, n + 1) running sums with a leading 0 column (int32: weights are small counts)."""
    out = np.zeros((values.shape[0], values.shape[1] + 1), np.int32)
    np.cumsum(values, axis=1, dtype=np.int32, out=out[:, 1:])
    return out


def _first_drawn(cum: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(b, X) first detection position >= ``start`` whose frame is drawn (D where none), per row.

    ``cum`` (b, D + 1): running detection weights; each row is non-decreasing, so one searchsorted
    over the rows laid end to end (each shifted above the previous) answers every row at once.
    """
    rows, width = cum.shape
    shift = (np.arange(rows, dtype=np.int64) * (int(cum[:, -1].max()) + 1))[:, None]
    flat = (cum + shift).ravel()
    query = cum[:, start] + shift  # (b, X)
    found = np.searchsorted(flat, query.ravel(), side="right").reshape(query.shape)
    return found - np.arange(rows)[:, None] * width - 1  # position p with cum[p + 1] > cum[start]


def _chunk_metrics(b: _Bin, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(AP, recall) of one chunk of resamples, ``weights`` (b, F) int32."""
    rows = len(weights)
    gt_total = (weights @ b.gt_per_frame).astype(np.float64)  # (b,)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall_at = (weights @ b.hit_per_frame).astype(np.float64) / gt_total
        cum = _cumsum0(weights[:, b.det_frame])  # (b, D + 1)
        cum_tp = _cumsum0(weights[:, b.tp_frame])
        cum_hit = _cumsum0(weights[:, b.hit_frame])
        count = cum[:, b.col_end + 1]
        valid = count > cum[:, b.col_start]  # a tie group none of whose frames is drawn is no point
        tp_cum, hits = cum_tp[:, b.col_tp], cum_hit[:, b.col_hit]
        if len(b.edge_start):
            pos = _first_drawn(cum, b.edge_start)  # (b, X): the first drawn group at or after each
            found = pos < len(b.det_frame)
            pos = np.minimum(pos, max(len(b.det_frame) - 1, 0))
            count = np.concatenate([count, np.take_along_axis(cum, b.pos_end[pos] + 1, axis=1)], axis=1)
            tp_cum = np.concatenate([tp_cum, np.take_along_axis(cum_tp, b.pos_tp[pos], axis=1)], axis=1)
            hits = np.concatenate([hits, np.take_along_axis(cum_hit, b.pos_hit[pos], axis=1)], axis=1)
            valid = np.concatenate([valid, found], axis=1)
        count, tp_cum, hits, valid = (a[:, b.order] for a in (count, tp_cum, hits, valid))
        precision = np.where(valid, tp_cum / np.maximum(count, 1), 0.0)
        recall = np.maximum.accumulate(np.where(valid, hits / gt_total[:, None], 0.0), axis=1)
        mrec = np.concatenate([np.zeros((rows, 1)), recall, np.ones((rows, 1))], axis=1)
        mpre = np.concatenate([np.zeros((rows, 1)), precision, np.zeros((rows, 1))], axis=1)
        mpre = np.maximum.accumulate(mpre[:, ::-1], axis=1)[:, ::-1]  # precision envelope: max to the right
        width = np.diff(mrec, axis=1)
        keep = np.any(width != 0, axis=0)  # one row: exactly metrics._voc_ap's steps, so the same sum
        ap = np.sum(width[:, keep] * mpre[:, 1:][:, keep], axis=1)
    return np.where(gt_total > 0, ap, np.nan), recall_at


def resample_metrics(matches: Matchable, weights: np.ndarray,
                     distance_range: DistanceRange = ALL_RANGE, score_threshold: float = 0.5,
                     iou_threshold: float = 0.5, iou: str = "bev") -> dict[str, np.ndarray]:
    """``{"ap": (B,), "recall": (B,)}`` of every resample; ``weights`` (B, F): times each frame is drawn.

    Row ``b`` equals :func:`coff.eval.metrics.evaluate` on the frames repeated ``weights[b]`` times
    (NaN where that resample has no GT in the range).
    """
    sm = _sorted(matches, iou_threshold, iou)
    weights = np.asarray(weights)
    if weights.ndim != 2 or weights.shape[1] != sm.n_frames:
        raise ValueError(f"weights must be (B, {sm.n_frames}), got {weights.shape}")
    if np.any(weights < 0):
        raise ValueError("weights must be >= 0")
    weights = weights.astype(np.int32)
    b = _bin(sm, distance_range, score_threshold)
    step = max(1, CHUNK_ELEMENTS // max(len(b.det_frame), 1))
    ap, recall = np.empty(len(weights)), np.empty(len(weights))
    for start in range(0, len(weights), step):  # chunks of resamples, each a (chunk, N) computation
        ap[start:start + step], recall[start:start + step] = _chunk_metrics(b, weights[start:start + step])
    return {"ap": ap, "recall": recall}


# ----------------------------------------------------------------------------- intervals

def bootstrap_weights(n_frames: int, n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> np.ndarray:
    """(B, F) int32 multinomial counts: each row draws ``F`` frames with replacement."""
    if n_resamples < 0 or n_frames < 0:
        raise ValueError("n_resamples and n_frames must be >= 0")
    if n_frames == 0 or n_resamples == 0:
        return np.zeros((n_resamples, n_frames), np.int32)
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_frames, np.full(n_frames, 1.0 / n_frames), size=n_resamples).astype(np.int32)


def percentile_interval(values: np.ndarray, level: float = LEVEL) -> list[float] | None:
    """``[low, high]`` percentile interval of the finite values, None if there is none."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return None
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(values, [tail, 100.0 - tail])
    return [float(low), float(high)]


def _finite(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _point(sm: SortedMatches, distance_range: DistanceRange, score_threshold: float) -> dict[str, float]:
    ones = np.ones((1, sm.n_frames), np.int32)
    out = resample_metrics(sm, ones, distance_range, score_threshold)
    return {"ap": float(out["ap"][0]), "recall": float(out["recall"][0])}


def bootstrap_ci(frames: Matchable, iou_threshold: float = 0.5,
                 score_threshold: float = 0.5, distance_range: DistanceRange = ALL_RANGE, iou: str = "bev",
                 n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> dict:
    """``{"ap", "recall", "ap_ci95", "recall_ci95"}`` of one split and range; intervals ``[low, high]``.

    ``ap`` / ``recall`` are the point estimates (all weights 1, equal to metrics.evaluate's); a value
    is None where undefined (no GT), and both intervals are None when ``n_resamples`` is 0.
    """
    sm = _sorted(frames, iou_threshold, iou)
    point = _point(sm, distance_range, score_threshold)
    out = {"ap": _finite(point["ap"]), "recall": _finite(point["recall"]), "ap_ci95": None, "recall_ci95": None}
    if n_resamples > 0 and sm.n_frames > 0:
        boot = resample_metrics(sm, bootstrap_weights(sm.n_frames, n_resamples, seed), distance_range, score_threshold)
        for key in ("ap", "recall"):
            if out[key] is not None:
                out[f"{key}_ci95"] = percentile_interval(boot[key])
    return out


def _difference(point_a: float, point_b: float, boot_a: np.ndarray | None, boot_b: np.ndarray | None) -> dict:
    diff = _finite(point_a - point_b)
    ci = percentile_interval(boot_a - boot_b) if diff is not None and boot_a is not None else None
    return {"diff_ap": diff, "diff_ap_ci95": ci,
            "significant": None if ci is None else bool(ci[0] > 0.0 or ci[1] < 0.0)}


def paired_difference(frames_a: Matchable, frames_b: Matchable, iou_threshold: float = 0.5, score_threshold: float = 0.5,
                      distance_range: DistanceRange = ALL_RANGE, iou: str = "bev",
                      n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> dict:
    """AP(a) − AP(b) on the same frames: ``{"diff_ap", "diff_ap_ci95", "significant"}``.

    Both use the same frame weights in each resample (paired bootstrap); ``significant``: the 95 %
    interval of the difference excludes 0 (None when there is no interval: no GT, or 0 resamples).
    """
    a, b = _sorted(frames_a, iou_threshold, iou), _sorted(frames_b, iou_threshold, iou)
    if a.n_frames != b.n_frames:
        raise ValueError(f"paired_difference: {a.n_frames} frames vs {b.n_frames}; pairs need the same frames")
    pa, pb = _point(a, distance_range, score_threshold), _point(b, distance_range, score_threshold)
    boot_a = boot_b = None
    if n_resamples > 0 and a.n_frames > 0:
        weights = bootstrap_weights(a.n_frames, n_resamples, seed)
        boot_a = resample_metrics(a, weights, distance_range, score_threshold)["ap"]
        boot_b = resample_metrics(b, weights, distance_range, score_threshold)["ap"]
    return _difference(pa["ap"], pb["ap"], boot_a, boot_b)


# ----------------------------------------------------------------------------- the metrics.json blocks

def pair_key(a: str, b: str) -> str:
    """Key of the pair in ``significance``: ``"a - b"`` (the difference is AP(a) − AP(b))."""
    return f"{a} - {b}"


def method_pairs(methods: Sequence[str]) -> list[tuple[str, str]]:
    """Every pair of main methods, the later one first (``coff - fcooper``, ``coff - ego``, ...)."""
    return [(methods[j], methods[i]) for j in range(len(methods)) for i in range(j)]


def summary_intervals(records: Sequence, methods: Sequence[str], cfg) -> dict:
    """Intervals for ``summarize``: ``{"methods": ..., "significance": ...}``.

    ``methods``: ``METHOD -> SCENARIO -> near/far/all -> {"ap_ci95", "recall_ci95"}`` (``[low, high]``
    or None).  ``significance``: ``SCENARIO -> "a - b" -> {"diff_ap", "diff_ap_ci95", "significant"}``
    for every pair of :func:`method_pairs` (bin ``all``).  ``records``: records.FrameRecord;
    ``cfg``: records.EvalConfig (``bootstrap`` resamples, 0 = intervals off; ``bootstrap_seed``).
    """
    n_resamples = int(getattr(cfg, "bootstrap", DEFAULT_RESAMPLES))
    seed = int(getattr(cfg, "bootstrap_seed", DEFAULT_SEED))
    if n_resamples < 0:
        raise ValueError("EvalConfig.bootstrap must be >= 0 (0 disables the intervals)")
    ranges: Mapping[str, DistanceRange] = {**{b: cfg.bins[b] for b in BINS}, "all": ALL_RANGE}
    scenarios = {kind: [i for i, r in enumerate(records) if r.kind == kind] for kind in KINDS}
    scenarios["all"] = list(range(len(records)))
    weights = {s: bootstrap_weights(len(idx), n_resamples, seed) for s, idx in scenarios.items()}
    out_methods: dict = {}
    points: dict = {}  # (method, scenario) -> point AP, bin all
    boots: dict = {}  # (method, scenario) -> (B,) AP, bin all
    for m in methods:
        present = [i for i, r in enumerate(records) if m in r.detections]
        sm = sort_matches(metrics.match_split(metric_frames(records, m), cfg.iou_threshold, cfg.iou))
        position = {rec: k for k, rec in enumerate(present)}  # record index -> the variant's frame index
        for s, idx in scenarios.items():
            blocks = out_methods.setdefault(m, {}).setdefault(s, {})
            mine = [k for k, rec in enumerate(idx) if rec in position]  # positions in the scenario list
            sub = subset_frames(sm, [position[idx[k]] for k in mine])
            w = weights[s][:, mine]
            for name, distance_range in ranges.items():
                point = _point(sub, distance_range, cfg.score_threshold)
                block = {"ap_ci95": None, "recall_ci95": None}
                boot = None
                if n_resamples > 0 and mine:
                    boot = resample_metrics(sub, w, distance_range, cfg.score_threshold)
                    for key in ("ap", "recall"):
                        if math.isfinite(point[key]):
                            block[f"{key}_ci95"] = percentile_interval(boot[key])
                blocks[name] = block
                if name == "all":
                    points[m, s] = point["ap"]
                    boots[m, s] = boot["ap"] if boot is not None else None
    significance = {s: {pair_key(a, b): _difference(points[a, s], points[b, s], boots[a, s], boots[b, s])
                        for a, b in method_pairs(list(methods))} for s in scenarios}
    return {"methods": out_methods, "significance": significance}


def with_intervals(methods_doc: dict, intervals: dict) -> dict:
    """``summarize``'s ``methods`` blocks with ``recall_ci95`` after ``recall`` and ``ap_ci95`` after ``ap``."""
    out = {}
    for m, scenarios in methods_doc.items():
        out[m] = {}
        for s, bins in scenarios.items():
            out[m][s] = {}
            for b, block in bins.items():
                ci = intervals.get(m, {}).get(s, {}).get(b, {})
                new = {}
                for key, value in block.items():
                    new[key] = value
                    if key in ("recall", "ap"):
                        new[f"{key}_ci95"] = ci.get(f"{key}_ci95")
                out[m][s][b] = new
    return out
