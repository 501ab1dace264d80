"""Every number of metrics.json, computed from the cached frame records (schema: docs/report-format.md).

:func:`summarize` assembles the document from one function per part: the metrics per scenario
(:mod:`coff.eval.records`), their bootstrap intervals (:mod:`coff.eval.stats`), the channel and
the defence, AP by relative heading (:mod:`coff.eval.heading`), per-frame gains over ego, the
detection range (:mod:`coff.eval.ranges`), bandwidth (:mod:`coff.eval.bandwidth`), the studies
(senders, Y, X, S reading) and the distribution of CoFF's S and X.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from coff.eval import bandwidth, metrics, stats
from coff.eval.ground_truth import RECEIVER_MIN_POINTS, receiver_visible, sender_map_coverage, sender_only
from coff.eval.heading import ap_by_relative_heading
from coff.eval.ranges import range_summaries
from coff.eval.records import (BINS, KINDS, SCENARIOS, EvalConfig, ExperimentRun, FrameRecord, by_scenario,
                               evaluate_records, finite, metric_frames)
from coff.fusion.coff import branch_shares
from coff.fusion.config import PAPER_CONSTANTS, FusionConfig
from coff.fusion.pipeline import MAP_METHODS
from coff.geometry.iou import bev_iou

GT_COUNTS = ("in_range", "counted", "excluded_few_points", "near", "far")
AP_TEXT = "all-point VOC interpolation over all scores >= cache_score_threshold, detections sorted across the whole split"


def summarize(run: ExperimentRun, cfg: EvalConfig, fusion_cfg: FusionConfig, context: dict | None = None) -> dict:
    """The metrics.json document (docs/report-format.md)."""
    records = run.records
    main = [v.name for v in run.variants if v.group == "main"]
    intervals = stats.summary_intervals(records, main, cfg)
    methods = stats.with_intervals({name: by_scenario(records, name, cfg) for name in main}, intervals["methods"])
    ranges, by_dist = range_summaries(records, main, cfg, run.grid)
    cooperative = [name for name in main if name != "ego"]
    bw = bandwidth.bandwidth_summary(records, main, [v.name for v in run.variants if v.group == "main"
                                                     and v.method in MAP_METHODS and v.method != "ego"])
    return {
        "config": {**(context or {}), "eval": cfg.to_dict(), "fusion": fusion_cfg.to_dict(),
                   "iou_threshold": cfg.iou_threshold, "score_threshold": cfg.score_threshold, "ap": AP_TEXT,
                   "seconds": round(run.seconds, 1), "notes": run.notes},
        "counts": counts_block(records),
        "methods": methods,
        "opencood_frame_order_ap": {m: finite(metrics.frame_order_ap(metric_frames(records, m), cfg.iou_threshold,
                                                                     cfg.iou)) for m in main},
        "significance": intervals["significance"],
        "channel": channel_summary(records, main, cfg, context),
        "by_relative_heading": {m: ap_by_relative_heading(records, m, cfg) for m in cooperative},
        "by_receiver_visibility": visibility_split(records, main, cfg),
        "sender_map_coverage": {kind: sender_map_coverage([r for r in records if kind == "all" or r.kind == kind])
                                for kind in SCENARIOS},
        "ego_receiver_visible": {"min_receiver_points": RECEIVER_MIN_POINTS,
                                 **by_scenario(receiver_visible(records), "ego", cfg)},
        "improvement_coff_over_fcooper_pct": improvement_block(methods),
        "bandwidth_bytes": bw["per_method"],
        "bandwidth": bw,
        "thresholds": {name: {f"{t:g}": evaluate_records(records, name, cfg, t)
                              for t in (cfg.low_score_threshold, cfg.score_threshold)} for name in main},
        "per_frame_improvement_over_ego_pct": {name: {b: percentiles(v) for b, v in
                                                      per_frame_improvement(records, name, cfg).items()}
                                               for name in cooperative},
        "per_frame_gain_over_ego_points": {name: {b: percentiles(v) for b, v in
                                                  per_frame_gain_points(records, name, cfg).items()}
                                           for name in cooperative},
        "detection_range": ranges,
        "by_distance": by_dist,
        **studies(run, cfg, fusion_cfg, methods["coff"]["all"]),
        "s_distribution": s_distribution(records, run, fusion_cfg),
    }


def visibility_split(records: Sequence[FrameRecord], main: Sequence[str], cfg: EvalConfig) -> dict:
    """metrics.json ``by_receiver_visibility``: AP of each method on the cars the receiver has points
    on, and on those it has none on (only a sender can add them), overall and by relative heading."""
    out = {}
    for name, subset in (("receiver_sees", receiver_visible(records, min_points=1)),
                         ("sender_only", sender_only(records))):
        out[name] = {m: {"all": evaluate_records(subset, m, cfg)["all"],
                         "by_relative_heading": ap_by_relative_heading(subset, m, cfg)} for m in main}
    return out


# ----------------------------------------------------------------------------- counts and gains

def counts_block(records: Sequence[FrameRecord]) -> dict:
    """metrics.json ``counts``: frames, scenarios, LiDARs, senders and GT per scenario kind."""
    def senders(rs) -> dict:
        return {str(n): sum(r.n_senders == n for r in rs) for n in sorted({r.n_senders for r in rs})}

    out = {}
    for kind in (*KINDS, "other"):
        rs = [r for r in records if r.kind == kind]
        if not rs and kind == "other":
            continue
        out[kind] = {"frames": len(rs), "scenarios": len({r.scenario for r in rs}),
                     "lidar": sorted({r.lidar for r in rs if r.lidar}), "senders": senders(rs),
                     **{k: int(sum(r.gt_stats[k] for r in rs)) for k in GT_COUNTS}}
    out["all"] = {"frames": len(records), "senders": senders(records),
                  **{k: int(sum(r.gt_stats[k] for r in records)) for k in GT_COUNTS}}
    return out


def improvement_pct(new: float | None, base: float | None) -> float | None:
    """(new - base) / base in %; None when either is missing or base is 0."""
    if new is None or base is None or base == 0:
        return None
    return 100.0 * (new - base) / base


def improvement_block(methods: dict) -> dict:
    """SCENARIO -> bin -> {recall, precision, ap}: CoFF's improvement over F-Cooper in %."""
    return {scenario: {b: {metric: improvement_pct(methods["coff"][scenario][b][metric],
                                                   methods["fcooper"][scenario][b][metric])
                           for metric in ("recall", "precision", "ap")} for b in (*BINS, "all")}
            for scenario in SCENARIOS}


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


def percentiles(values: Sequence[float]) -> dict:
    """n, min, p10, p20, median, p80, p90, max and mean of ``values`` (``{"n": 0}`` when empty)."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return {"n": 0}
    qs = np.percentile(values, [10, 20, 50, 80, 90])
    return {"n": int(len(values)), "min": float(values.min()), "p10": float(qs[0]), "p20": float(qs[1]),
            "median": float(qs[2]), "p80": float(qs[3]), "p90": float(qs[4]), "max": float(values.max()),
            "mean": float(values.mean())}


# ----------------------------------------------------------------------------- channel and defence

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
        senders = sum(r.senders for r in rows)
        out["methods"][m] = {
            "removed_boxes": int(sum(r.removed for r in rows)),
            "flagged_sender_share": finite(sum(r.flagged for r in rows) / senders) if senders else None,
            "corrected_sender_share": finite(sum(r.corrected for r in rows) / senders) if senders else None,
            "ms_per_sender": finite(sum(r.ms for r in rows) / senders) if senders else None,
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
    return finite(hit / total) if total else None


# ----------------------------------------------------------------------------- studies

def constants_label(fusion_cfg: FusionConfig) -> str:
    """The sensitivity table's row of the run's own X / Y constants."""
    paper = all(getattr(fusion_cfg, k) == v for k, v in PAPER_CONSTANTS.items())
    return "paper constants" if paper else "the run's constants (unscaled)"


def studies(run: ExperimentRun, cfg: EvalConfig, fusion_cfg: FusionConfig, coff_all: dict) -> dict:
    """metrics.json ``senders``, ``sensitivity`` and ``s_mode``: the variants beside the main methods."""
    records, variants = run.records, run.variants
    senders = {}
    for n in sorted({v.n_senders for v in variants if v.group == "senders"}):
        subset = [r for r in records if r.n_senders >= n]
        senders[str(n)] = {"frames": len(subset), "ego": evaluate_records(subset, "ego", cfg),
                           **{m: evaluate_records(subset, f"{m}_s{n}", cfg) for m in ("fcooper", "coff")}}
    sensitivity = {group: {v.label: evaluate_records(records, v.name, cfg) for v in variants if v.group == group}
                   for group in ("y", "x")}
    if sensitivity["x"]:
        sensitivity["x"][constants_label(fusion_cfg)] = coff_all
    s_modes = {v.label: evaluate_records(records, v.name, cfg) for v in variants if v.group == "s_mode"}
    s_modes[f"s_mode={fusion_cfg.s_mode} (default)"] = coff_all
    return {"senders": senders, "sensitivity": sensitivity, "s_mode": s_modes}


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
        low, middle, high = branch_shares(s, variant.fusion)
        out[variant.fusion.s_mode] = {
            "variant": variant.name, "S": percentiles(s),
            "X": percentiles(s_values(records, variant.name, "x")),
            "overlap_fraction": percentiles(s_values(records, variant.name, "overlap_fraction")),
            "branch_share": {"S<t1": finite(low), "t1<=S<t2": finite(middle), "S>=t2": finite(high)},
            "t1": variant.fusion.t1, "t2": variant.fusion.t2,
        }
    return out
