"""The report's figures: CDFs, PR curves, recall by distance, the studies, bandwidth and the showcase frames.

:func:`make_figures` draws every PNG that report.md links, from the summary and the records
(:mod:`coff.eval.plots` does the drawing).
"""
from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from coff.data.render import agent_colour
from coff.eval import bandwidth, metrics, plots
from coff.eval.protocols import TRAINED
from coff.eval.ranges import detected_ranges
from coff.eval.records import BINS, EvalConfig, ExperimentRun, metric_frames
from coff.eval.summaries import per_frame_gain_points, per_frame_improvement
from coff.geometry.transforms import sender_to_receiver, transform_points

METHOD_TITLES = {
    "ego": "Ego (no cooperation)", "late": "Late (boxes)", "early": "Cooper (early, points)",
    "fcooper": "F-Cooper (maxout)", "coff_noenh": "CoFF w/o enhancement", "coff": "CoFF",
    TRAINED: "CoFF (CoFF-trained weights)",
}
FIRST_PANELS = ("receiver", "sender", "fcooper", "coff")  # the showcase's main figure; every other method after


def _nan(value) -> float:
    return float("nan") if value is None else float(value)


def make_figures(run: ExperimentRun, summary: dict, cfg: EvalConfig, out: Path,
                 draw: Callable[[Sequence[Callable[[], Path]]], list[Path]] | None = None) -> dict[str, Path]:
    """Every PNG of the report into ``out``; returns name -> path.

    The data of each figure is gathered here; the drawing is a job (one plot call with its data) that
    ``draw`` runs: here, in turn, by default, or on the workers of ``coff eval --workers``."""
    out = Path(out)
    main = list(summary["methods"])
    jobs = {**_cdf_figures(run.records, main, cfg, out), **_curve_figures(run.records, summary, main, cfg, out),
            **_study_figures(run.records, summary, out)}
    jobs["bandwidth"] = _bandwidth_figure(summary["bandwidth"], out)
    jobs.update(_showcase_figures(run, main, cfg, out))
    paths = (draw or _draw_here)(list(jobs.values()))
    return dict(zip(jobs, paths))


def _draw_here(jobs: Sequence[Callable[[], Path]]) -> list[Path]:
    return [job() for job in jobs]


def _cdf_figures(records, main: Sequence[str], cfg: EvalConfig, out: Path) -> dict[str, partial]:
    """Per-frame improvement and gain over ego (paper Fig. "CDF vs precision improvement"), detection range."""
    compare = [m for m in main if m not in ("ego", "late")]
    imp = {m: per_frame_improvement(records, m, cfg) for m in compare}
    gain = {m: per_frame_gain_points(records, m, cfg) for m in compare}
    figs = {"cdf_improvement": partial(plots.plot_cdfs,
        {f"{b} (< {cfg.near_far_m:g} m)" if b == "near" else f"{b} (>= {cfg.near_far_m:g} m)":
         {m: imp[m][b] for m in compare} for b in BINS},
        "per-frame recall improvement over ego (%)", out / "cdf_improvement.png",
        "Per-frame improvement over single-vehicle detection (frames where ego detects >= 1 car)")}
    figs["cdf_gain_points"] = partial(plots.plot_cdfs,
        {b: {m: gain[m][b] for m in compare} for b in BINS},
        "per-frame recall gain over ego (percentage points)", out / "cdf_gain_points.png",
        "Per-frame recall gain over single-vehicle detection (every frame with GT in the bin)")
    # Detection range (paper Fig. "CDF vs range of detected objects").
    ranges = {m: detected_ranges(records, m, cfg) for m in main}
    figs["cdf_range"] = partial(plots.plot_cdfs, {"range of detected cars": ranges}, "distance from the receiver (m)",
                                        out / "cdf_range.png", "Detection range (IoU 0.5, confidence 0.5)")
    return figs


def _curve_figures(records, summary: dict, main: Sequence[str], cfg: EvalConfig, out: Path) -> dict[str, partial]:
    """PR curves with the 0.3 / 0.5 operating points, recall by distance, recall at both thresholds."""
    curves, marks = {}, {}
    for m in main:
        frames = metric_frames(records, m)
        if frames:
            precision, recall, _ = metrics.pr_curve(frames, iou_threshold=cfg.iou_threshold, iou=cfg.iou)
            curves[m] = (np.asarray(precision), np.asarray(recall))
            marks[m] = [(b["all"]["recall"], b["all"]["precision"], t) for t, b in summary["thresholds"][m].items()
                        if b["all"]["recall"] is not None and b["all"]["precision"] is not None]
    figs = {"pr_curves": partial(plots.plot_pr_curves, curves, out / "pr_curves.png", marks,
                                              "Precision-recall, all frames (dots: confidence 0.3 / 0.5)")}
    series = {}
    for m in main:
        bd = summary["by_distance"][m]
        if bd["recall"]:
            centres = (np.asarray(bd["edges"][:-1]) + np.asarray(bd["edges"][1:])) / 2
            series[m] = (centres, np.array([np.nan if r is None else r for r in bd["recall"]]))
    figs["by_distance"] = partial(plots.plot_curves, series, "distance from the receiver (m, bin centre)",
                                            "recall (IoU 0.5, conf. 0.5)", out / "by_distance.png",
                                            f"Recall by distance ({cfg.range_bin_m:g} m bins)")
    groups = {}
    for b in BINS:
        for t in summary["thresholds"][main[0]]:
            groups[f"{b} @ {t}"] = {m: _nan(summary["thresholds"][m][t][b]["recall"])
                                    for m in ("ego", "fcooper", "coff", TRAINED) if m in summary["thresholds"]}
    figs["thresholds"] = partial(plots.plot_bars, groups, "recall", out / "thresholds.png",
                                         "Recall at confidence 0.3 vs 0.5 (all frames, IoU 0.5)")
    return figs


def _study_figures(records, summary: dict, out: Path) -> dict[str, partial]:
    """Number of senders, sensitivity to Y, and the distribution of S under both readings."""
    figs = {}
    if summary["senders"]:
        ns = sorted(summary["senders"], key=int)
        s_series = {f"{m} {b}": (np.array([int(n) for n in ns]),
                                 np.array([_nan(summary["senders"][n][m][b]["recall"]) for n in ns]))
                    for m in ("ego", "fcooper", "coff") for b in BINS}
        figs["senders"] = partial(plots.plot_curves, s_series, "senders fused (nearest first)", "recall (IoU 0.5, conf. 0.5)",
                                            out / "senders.png", "1, 2, 3 senders (frames with at least that many)",
                                            integer_x=True)
    y = summary["sensitivity"].get("y") or {}
    if y:
        ys = np.array([float(k.split("=")[1]) for k in y])
        figs["sensitivity_y"] = partial(plots.plot_curves,
            {f"{metric} {b}": (ys, np.array([_nan(v[b][metric]) for v in y.values()]))
             for metric, b in (("ap", "all"), ("recall", "near"), ("recall", "far"), ("precision", "all"))},
            "enhancement Y", "value", out / "sensitivity_y.png", "CoFF sensitivity to Y")
    sd = summary["s_distribution"]
    if sd:
        s_hist = {}
        for mode, block in sd.items():
            values = [v for r in records for info in r.infos.get(block["variant"], []) for v in np.ravel(info.get("s", []))]
            s_hist[f"S, s_mode={mode}"] = np.asarray(values, dtype=float)
        t = next(iter(sd.values()))
        figs["s_distribution"] = partial(plots.plot_histograms, s_hist, "S", out / "s_distribution.png",
                                                       "Distribution of S on this data (per sender; per channel for per_channel)",
                                                       {"t1": t["t1"], "t2": t["t2"]}, log_x=True)
    return figs


def _bandwidth_figure(bw: dict, out: Path) -> partial:
    groups = {m: {"bytes/frame": max(v, 1.0)} for m, v in bw["per_method"].items() if m != "ego"}
    groups.update({f"map {k}": {"bytes/frame": max(v, 1.0)} for k, v in bw["encodings"].items()})
    return partial(plots.plot_bars, groups, "bytes per frame (all senders)", out / "bandwidth.png", "Payload per frame",
                           log_y=True, hline=(bandwidth.LINK_BUDGET_BYTES, "27 Mbit/s at 10 Hz"))


def _showcase_figures(run: ExperimentRun, main: Sequence[str], cfg: EvalConfig, out: Path) -> dict[str, partial]:
    """BEV pictures and heatmaps of the showcase frames: receiver, sender, F-Cooper, CoFF, then the others."""
    figs = {}
    for show in run.showcases:
        tag = f"{show.kind}_{show.frame.scenario}_{show.frame.timestamp}"
        panels = _showcase_panels(show, [m for m in main if m != "ego"], cfg.score_threshold)
        title = f"{show.frame.scenario} / {show.frame.timestamp}: green = ground truth, red = predictions"
        figs[f"bev_{show.kind}"] = partial(plots.plot_bev_panels,
            [panels[k] for k in FIRST_PANELS if k in panels], run.grid, out / f"bev_{tag}.png", title)
        others = [p for k, p in panels.items() if k not in FIRST_PANELS]
        if others:
            figs[f"bev_{show.kind}_others"] = partial(plots.plot_bev_panels, others, run.grid, out / f"bev_{tag}_others.png", title)
        figs[f"heatmap_{show.kind}"] = partial(plots.plot_heatmaps, show.heatmaps, run.grid, out / f"heatmap_{tag}.png",
                                                           show.overlap, f"{show.frame.scenario} / {show.frame.timestamp}: "
                                                           "max over the channels")
    return figs


def _showcase_panels(show, detections_for: Sequence[str], score_threshold: float) -> dict[str, plots.BEVPanel]:
    """Receiver alone, first sender alone, and one panel per fused method, all in the receiver frame."""
    frame = show.frame
    receiver = frame.receiver
    to_receiver = [sender_to_receiver(frame.agents[i].pose, receiver.pose) for i in show.sender_order]
    colours = [agent_colour(k + 1) for k in range(len(show.sender_order))]
    sender_clouds = [(transform_points(frame.agents[i].points, T), f"sender {k + 1} points", colours[k])
                     for k, (i, T) in enumerate(zip(show.sender_order, to_receiver))]
    receiver_agent = (np.eye(4), "receiver", agent_colour(0))
    sender_agents = [(T, f"sender {k + 1}", colours[k]) for k, T in enumerate(to_receiver)]
    receiver_cloud = (receiver.points, "receiver points", plots.RECEIVER_POINTS)

    def shown(d):
        return d.boxes[d.scores >= score_threshold]

    panels = {
        "receiver": plots.BEVPanel("Receiver alone (ego)", [receiver_cloud], show.gt_boxes,
                                   shown(show.detections["ego"]), [receiver_agent]),
        "sender": plots.BEVPanel("Sender 1 alone (its boxes, moved)", sender_clouds[:1], show.gt_boxes,
                                 shown(show.sender_only), sender_agents[:1]),
    }
    for name in detections_for:
        if name in show.detections:
            panels[name] = plots.BEVPanel(METHOD_TITLES.get(name, name), [receiver_cloud] + sender_clouds,
                                          show.gt_boxes, shown(show.detections[name]),
                                          [receiver_agent] + sender_agents, show.overlap)
    return panels
