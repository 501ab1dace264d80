"""Writing the evaluation: metrics.json, the figures, and report.md mirroring the paper.

:func:`write_outputs` is what ``coff eval`` and ``coff demo`` call; :func:`main_table` is the text
table printed to stdout.  The schema of metrics.json is documented in docs/report-format.md.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from coff.eval import bandwidth, metrics, plots
from coff.eval.experiments import (BINS, KINDS, PAPER_LIDAR, TRAINED, EvalConfig, ExperimentRun,
                                   detected_ranges, metric_frames, per_frame_gain_points, per_frame_improvement)
from coff.data.render import agent_colour
from coff.geometry.transforms import sender_to_receiver, transform_points

METHOD_TITLES = {
    "ego": "Ego (no cooperation)", "late": "Late (boxes)", "early": "Cooper (early, points)",
    "fcooper": "F-Cooper (maxout)", "coff_noenh": "CoFF w/o enhancement", "coff": "CoFF",
    TRAINED: "CoFF (CoFF-trained weights)",
}
# Table "Precision comparison among Cooper, F-Cooper, CoFF ..." of the paper, (near, far) in %.
PAPER_TABLE = {
    "multilane": {"early": (77.46, 71.42), "fcooper": (65.51, 52.78), "coff_noenh": (75.86, 56.76),
                  "coff": (82.75, 70.27), "improvement": (26.32, 33.14)},
    "intersection": {"early": (80.21, 72.37), "fcooper": (54.28, 28.57), "coff_noenh": (62.75, 34.61),
                     "coff": (72.54, 59.25), "improvement": (33.64, 107.38)},
    "parking": {"early": (71.88, 56.94), "fcooper": (51.85, 21.05), "coff_noenh": (60.71, 28.57),
                "coff": (64.28, 57.14), "improvement": (23.97, 171.44)},
}
PAPER_DATASET = {"multilane": "KITTI (HDL-64)", "intersection": "T&J (VLP-16)", "parking": "T&J (VLP-16)"}
# A table left commented out in the paper's source: "precision" at confidence 0.5 and 0.3, (near, far).
PAPER_THRESHOLDS = {"fcooper": {"0.5": (54.43, 23.71), "0.3": (69.22, 35.51)},
                    "coff": {"0.5": (75.37, 59.74), "0.3": (81.55, 67.19)}}
PAPER_TEXT = {
    "overall_near": {"coff": 70.51, "fcooper": 52.13}, "overall_far": {"coff": 58.18, "fcooper": 23.07},
    "max_range_m": {"fcooper": 35.0, "coff": 50.0}, "near_share_of_detected": {"fcooper": 0.83, "coff": 0.61},
}
FEATURE_ENCODING_TEXT = {
    "wire": "real signed V2V messages (coff.v2v.message defaults: cell-sparse fp16 + zstd, ECDSA signature)",
    "sparse16": "cell-sparse fp16 maps (flat cell index + C fp16 values per non-empty cell; coff.v2v absent)",
}
PAPER_METRIC_NOTE = (
    "The paper's \"precision\" column is described as \"comparing the true detected vehicles against the "
    "ground truth\" at IoU 0.5 and confidence 0.5, i.e. TP / GT: it is most likely **recall** in today's "
    "terms (precision would compare true detections against all detections). We therefore set our "
    "**recall** beside the paper's numbers, and report precision and AP too.")


# ----------------------------------------------------------------------------- json

def _json_safe(value):
    """NaN / inf -> None, numpy -> python, recursively (metrics.json never has NaN)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else None
    return value


def write_metrics(summary: dict, path: Path) -> Path:
    """metrics.json with NaN written as null."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_json_safe(summary), indent=1, allow_nan=False))
    return path


# ----------------------------------------------------------------------------- text helpers

def _pct(value, digits: int = 1) -> str:
    return "–" if value is None else f"{100 * value:.{digits}f}"


def _num(value, digits: int = 1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _signed(value) -> str:
    return "–" if value is None else f"{value:+.1f}"


def _ci(interval, digits: int = 1) -> str:
    """A 95 % interval (coff.eval.stats) as ``" [low, high]"`` in %, an empty string when there is none."""
    return "" if not interval else f" [{100 * interval[0]:.{digits}f}, {100 * interval[1]:.{digits}f}]"


def _ap_cell(block: dict, metric: str = "ap") -> str:
    """A value in %, with its bootstrap interval beside it for AP (``54.0 [49.1, 58.8]``)."""
    return _pct(block[metric]) + (_ci(block.get("ap_ci95")) if metric == "ap" and block[metric] is not None else "")


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _methods(summary: dict) -> list[str]:
    return list(summary["methods"])


def _row_label(summary: dict, kind: str) -> str:
    lidars = summary.get("counts", {}).get(kind, {}).get("lidar") or []
    return f"{kind} ({', '.join(lidars)})" if lidars else kind


def _present(summary: dict) -> list[str]:
    """Scenario rows with frames, then 'all'."""
    counts = summary.get("counts", {})
    return [k for k in KINDS if counts.get(k, {}).get("frames")] + ["all"]


def paper_style_table(summary: dict, metric: str = "recall") -> str:
    """Rows = scenarios, columns = methods ("near / far" in %), + CoFF's improvement over F-Cooper."""
    methods = _methods(summary)
    header = ["scenario"] + [f"{m} near / far" for m in methods] + ["CoFF vs F-Cooper near / far (%)"]
    rows = []
    for kind in _present(summary):
        cells = [_row_label(summary, kind)]
        for m in methods:
            blocks = summary["methods"][m][kind]
            cells.append(f"{_ap_cell(blocks['near'], metric)} / {_ap_cell(blocks['far'], metric)}")
        imp = summary["improvement_coff_over_fcooper_pct"][kind]
        cells.append(f"{_signed(imp['near'][metric])} / {_signed(imp['far'][metric])}")
        rows.append(cells)
    return _md_table(header, rows)


def significance_table(summary: dict) -> str:
    """Per scenario and pair of methods: AP(a) − AP(b) in points, its 95 % paired bootstrap interval."""
    rows = []
    for kind in _present(summary):
        for pair, d in summary.get("significance", {}).get(kind, {}).items():
            flag = "–" if d["significant"] is None else ("yes" if d["significant"] else "no")
            interval = d["diff_ap_ci95"]
            rows.append([_row_label(summary, kind), pair.replace(" - ", " − "),
                         _signed(None if d["diff_ap"] is None else 100 * d["diff_ap"]),
                         "–" if not interval else f"[{100 * interval[0]:+.1f}, {100 * interval[1]:+.1f}]", flag])
    return _md_table(["scenario", "a − b", "ΔAP (points)", "95 % interval", "significant"], rows) if rows else ""


def _differences_section(summary: dict) -> list[str]:
    table = significance_table(summary)
    if not table:
        return []
    return ["### Differences in AP@0.5 (all ranges), 95 % paired bootstrap", "",
            "AP of method a minus AP of method b, in percentage points; both resampled with the same frames in "
            "each bootstrap resample. Significant: the 95 % interval of the difference excludes 0.", "",
            table, ""]


def side_by_side_table(summary: dict) -> str:
    """Our recall next to the paper's "precision", per row and method, "near / far" (%)."""
    cols = ("early", "fcooper", "coff_noenh", "coff")
    header = ["scenario", "source"] + [f"{c} near / far" for c in cols] + ["CoFF vs F-Cooper (%)"]
    rows = []
    for kind in KINDS:
        paper = PAPER_TABLE[kind]
        rows.append([kind, f"paper: {PAPER_DATASET[kind]}"] + [f"{paper[c][0]:.1f} / {paper[c][1]:.1f}" for c in cols]
                    + [f"{paper['improvement'][0]:+.1f} / {paper['improvement'][1]:+.1f}"])
        if summary.get("counts", {}).get(kind, {}).get("frames"):
            ours = summary["methods"]
            imp = summary["improvement_coff_over_fcooper_pct"][kind]["near"], \
                summary["improvement_coff_over_fcooper_pct"][kind]["far"]
            lidar = ", ".join(summary["counts"][kind].get("lidar") or [PAPER_LIDAR[kind] + "?"])
            rows.append([kind, f"ours (recall): sim {lidar}"]
                        + [f"{_pct(ours[c][kind]['near']['recall'])} / {_pct(ours[c][kind]['far']['recall'])}" for c in cols]
                        + [f"{_signed(imp[0]['recall'])} / {_signed(imp[1]['recall'])}"])
    return _md_table(header, rows)


def main_table(summary: dict) -> str:
    """The table printed by ``coff eval`` / ``coff demo``: recall near/far (%) per scenario and method."""
    methods = _methods(summary)
    width = max(len(_row_label(summary, k)) for k in _present(summary)) + 2
    head = "scenario".ljust(width) + "".join(f"{m:>15}" for m in methods) + f"{'CoFF/F-Cooper':>15}"
    sub = " " * width + "".join(f"{'near / far':>15}" for _ in methods) + f"{'near / far %':>15}"
    lines = ["Recall (%) at IoU 0.5, confidence 0.5 (the paper's 'precision'); AP in metrics.json",
             head, sub]
    for kind in _present(summary):
        row = _row_label(summary, kind).ljust(width)
        for m in methods:
            blocks = summary["methods"][m][kind]
            row += f"{_pct(blocks['near']['recall']):>7} /{_pct(blocks['far']['recall']):>6}"
        imp = summary["improvement_coff_over_fcooper_pct"][kind]
        row += f"{_signed(imp['near']['recall']):>8} /{_signed(imp['far']['recall']):>6}"
        lines.append(row)
    ap = "  ".join(f"{m}={_ap_cell(summary['methods'][m]['all']['all'])}" for m in methods)
    lines.append(f"AP@0.5 (all frames, %, 95% bootstrap interval): {ap}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- figures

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


def make_figures(run: ExperimentRun, summary: dict, cfg: EvalConfig, out: Path) -> dict[str, Path]:
    """Every PNG of the report into ``out``; returns name -> path."""
    out = Path(out)
    records, figs = run.records, {}
    main = _methods(summary)
    compare = [m for m in main if m != "ego"]

    # Per-frame improvement over ego (paper Fig. "CDF vs precision improvement").
    imp = {m: per_frame_improvement(records, m, cfg) for m in compare}
    figs["cdf_improvement"] = plots.plot_cdfs(
        {f"{b} (< {cfg.near_far_m:g} m)" if b == "near" else f"{b} (>= {cfg.near_far_m:g} m)":
         {m: imp[m][b] for m in ("fcooper", "coff_noenh", "coff", TRAINED, "early") if m in imp} for b in BINS},
        "per-frame recall improvement over ego (%)", out / "cdf_improvement.png",
        "Per-frame improvement over single-vehicle detection (frames where ego detects >= 1 car)")

    gain = {m: per_frame_gain_points(records, m, cfg) for m in compare}
    figs["cdf_gain_points"] = plots.plot_cdfs(
        {b: {m: gain[m][b] for m in ("fcooper", "coff_noenh", "coff", TRAINED, "early") if m in gain} for b in BINS},
        "per-frame recall gain over ego (percentage points)", out / "cdf_gain_points.png",
        "Per-frame recall gain over single-vehicle detection (every frame with GT in the bin)")

    # Detection range (paper Fig. "CDF vs range of detected objects").
    ranges = {m: detected_ranges(records, m, cfg) for m in main}
    figs["cdf_range"] = plots.plot_cdfs({"range of detected cars": ranges}, "distance from the receiver (m)",
                                        out / "cdf_range.png", "Detection range (IoU 0.5, confidence 0.5)")

    # PR curves with the 0.3 / 0.5 operating points.
    curves, marks = {}, {}
    for m in main:
        frames = metric_frames(records, m)
        if frames:
            precision, recall, _ = metrics.pr_curve(frames, iou_threshold=cfg.iou_threshold, iou=cfg.iou)
            curves[m] = (np.asarray(precision), np.asarray(recall))
            marks[m] = [(b["all"]["recall"], b["all"]["precision"], t) for t, b in summary["thresholds"][m].items()
                        if b["all"]["recall"] is not None and b["all"]["precision"] is not None]
    figs["pr_curves"] = plots.plot_pr_curves(curves, out / "pr_curves.png", marks,
                                             "Precision-recall, all frames (dots: confidence 0.3 / 0.5)")

    # By-distance recall.
    series = {}
    for m in main:
        bd = summary["by_distance"][m]
        if bd["recall"]:
            centres = (np.asarray(bd["edges"][:-1]) + np.asarray(bd["edges"][1:])) / 2
            recall = np.array([np.nan if r is None else r for r in bd["recall"]])
            series[m] = (centres, recall)
    figs["by_distance"] = plots.plot_curves(series, "distance from the receiver (m, bin centre)",
                                            "recall (IoU 0.5, conf. 0.5)", out / "by_distance.png",
                                            f"Recall by distance ({cfg.range_bin_m:g} m bins)")

    # Confidence threshold 0.3 vs 0.5.
    groups = {}
    for b in BINS:
        for t in summary["thresholds"][main[0]]:
            groups[f"{b} @ {t}"] = {m: _nan(summary["thresholds"][m][t][b]["recall"])
                                    for m in ("ego", "fcooper", "coff", TRAINED) if m in summary["thresholds"]}
    figs["thresholds"] = plots.plot_bars(groups, "recall", out / "thresholds.png",
                                         "Recall at confidence 0.3 vs 0.5 (all frames, IoU 0.5)")

    # Number of senders.
    if summary["senders"]:
        ns = sorted(summary["senders"], key=int)
        s_series = {}
        for m in ("ego", "fcooper", "coff"):
            for b in BINS:
                s_series[f"{m} {b}"] = (np.array([int(n) for n in ns]),
                                        np.array([_nan(summary["senders"][n][m][b]["recall"]) for n in ns]))
        figs["senders"] = plots.plot_curves(s_series, "senders fused (nearest first)", "recall (IoU 0.5, conf. 0.5)",
                                            out / "senders.png", "1, 2, 3 senders (frames with at least that many)",
                                            integer_x=True)

    # Sensitivity to Y and to the X constants.
    y = summary["sensitivity"].get("y") or {}
    if y:
        ys = np.array([float(k.split("=")[1]) for k in y])
        figs["sensitivity_y"] = plots.plot_curves(
            {f"{metric} {b}": (ys, np.array([_nan(v[b][metric]) for v in y.values()]))
             for metric, b in (("ap", "all"), ("recall", "near"), ("recall", "far"), ("precision", "all"))},
            "enhancement Y", "value", out / "sensitivity_y.png", "CoFF sensitivity to Y")

    # Distribution of S under both readings.
    sd = summary["s_distribution"]
    if sd:
        s_hist = {}
        for mode, block in sd.items():
            variant = block["variant"]
            values = [v for r in records for info in r.infos.get(variant, []) for v in np.ravel(info.get("s", []))]
            s_hist[f"S, s_mode={mode}"] = np.asarray(values, dtype=float)
        t = next(iter(sd.values()))
        figs["s_distribution"] = plots.plot_histograms(s_hist, "S", out / "s_distribution.png",
                                                       "Distribution of S on this data (per sender; per channel for per_channel)",
                                                       {"t1": t["t1"], "t2": t["t2"]}, log_x=True)

    # Bandwidth.
    bw = summary["bandwidth"]
    groups = {m: {"bytes/frame": max(v, 1.0)} for m, v in bw["per_method"].items() if m != "ego"}
    groups.update({f"map {k}": {"bytes/frame": max(v, 1.0)} for k, v in bw["encodings"].items()})
    figs["bandwidth"] = plots.plot_bars(groups, "bytes per frame (all senders)", out / "bandwidth.png",
                                        "Payload per frame", log_y=True,
                                        hline=(bandwidth.LINK_BUDGET_BYTES, "27 Mbit/s at 10 Hz"))

    # BEV pictures and heatmaps of the showcase frames.
    for show in run.showcases:
        tag = f"{show.kind}_{show.frame.scenario}_{show.frame.timestamp}"
        panels = _showcase_panels(show, ("fcooper", "coff", "late", "early", "coff_noenh", TRAINED),
                                  cfg.score_threshold)
        title = f"{show.frame.scenario} / {show.frame.timestamp}: green = ground truth, red = predictions"
        figs[f"bev_{show.kind}"] = plots.plot_bev_panels(
            [panels[k] for k in ("receiver", "sender", "fcooper", "coff") if k in panels], run.grid,
            out / f"bev_{tag}.png", title)
        others = [panels[k] for k in ("late", "early", "coff_noenh", TRAINED) if k in panels]
        if others:
            figs[f"bev_{show.kind}_others"] = plots.plot_bev_panels(others, run.grid, out / f"bev_{tag}_others.png", title)
        figs[f"heatmap_{show.kind}"] = plots.plot_heatmaps(show.heatmaps, run.grid, out / f"heatmap_{tag}.png",
                                                           show.overlap, f"{show.frame.scenario} / {show.frame.timestamp}: "
                                                           "max over the channels")
    return figs


def _nan(value) -> float:
    return float("nan") if value is None else float(value)


# ----------------------------------------------------------------------------- markdown

def _img(figs: dict, name: str, out: Path, alt: str) -> str:
    if name not in figs:
        return ""
    return f"![{alt}]({Path(figs[name]).relative_to(out).as_posix()})\n"


def protocol_note(summary: dict) -> str:
    """Which weights ran which method (both protocols), and the alignment each used."""
    config = summary.get("config", {})
    weights = config.get("weights")
    if not isinstance(weights, dict):
        return "Protocol: not recorded."
    used = ", ".join(f"`{m}` on `{k}` ({weights[k]['align']} alignment, {weights[k]['split']} split)"
                     for m, k in config.get("method_weights", {}).items() if k in weights)
    if config.get("protocol") == "paper":
        return ("Protocol `paper`: one extractor, trained once, runs every method; fusion is applied at inference. "
                + used + ".")
    return ("Protocol `per-method`: every method runs on weights trained with its own fusion in the loop "
            "(late fusion on the ego weights). " + used + ".")


def _gt_rule_text(eval_cfg: dict) -> str:
    if eval_cfg.get("gt_rule") == "opencood":
        return ("OpenCOOD's rule (`--gt-rule opencood`): boxes whose eight corners all lie inside the receiver's "
                "x, y and z range, seen or not.")
    return (f"Cars inside the receiver's BEV range with at least {eval_cfg['min_points']} LiDAR point(s) on them "
            "in any agent's cloud (configurable with `--min-points`; 0 = every car in range; `--gt-rule opencood` "
            "for OpenCOOD's rule).")


def _senders_cell(counts: dict) -> str:
    """``0: 2, 1: 5`` — how many frames fused how many senders (0 = the receiver alone)."""
    by = counts.get("senders")
    return ", ".join(f"{n}: {k}" for n, k in sorted(by.items(), key=lambda kv: int(kv[0]))) if by else ""


def write_report(summary: dict, figs: dict[str, Path], out: Path) -> Path:
    """report.md: the tables and figures, in the order of the paper's experiment section."""
    out = Path(out)
    cfg = summary["config"]
    counts = summary["counts"]
    lines = ["# coff evaluation report", ""]
    lines += [f"Data: `{cfg.get('data', '?')}` split `{cfg.get('split', '?')}`; weights `{cfg.get('weights', '?')}` "
              f"(model id `{cfg.get('model_id', '?')}`); {counts['all']['frames']} frames; "
              f"IoU {cfg['iou_threshold']} ({cfg['eval']['iou']}), confidence {cfg['score_threshold']}; "
              f"AP = {cfg['ap']}. Evaluation took {cfg['seconds']} s.", ""]
    for note in cfg.get("notes", []):
        lines.append(f"> Note: {note}")
    lines += ["", "## Which ground truth counts", "", _gt_rule_text(cfg["eval"]),
              f"Near/far split at {cfg['eval']['near_far_m']:g} m from the receiver.", ""]
    rows = [[_row_label(summary, k), c["frames"], c.get("scenarios", ""), _senders_cell(c), c["in_range"], c["counted"],
             c["excluded_few_points"], c["near"], c["far"]] for k, c in counts.items() if c.get("frames")]
    lines += [_md_table(["scenario", "frames", "scenarios", "frames by senders used", "GT in range", "GT counted",
                         "excluded", "near", "far"], rows), ""]
    lines += ["## The paper's table", "", PAPER_METRIC_NOTE, "",
              "### Ours: recall (%) near / far", "", paper_style_table(summary, "recall"), "",
              "### Ours: precision (%) near / far", "", paper_style_table(summary, "precision"), "",
              "### Ours: AP@0.5 (%) near / far (all scores)", "", paper_style_table(summary, "ap"), "",
              "AP in brackets: 95 % bootstrap interval (frames resampled with replacement; docs/report-format.md).", "",
              *_differences_section(summary),
              "### Side by side with the paper (paper: its \"precision\"; ours: recall)", "",
              side_by_side_table(summary), "",
              "The paper's rows come from real data (KITTI HDL-64 and the T&J VLP-16 set); ours from the coff "
              "simulator with the same LiDAR models, so only the *pattern* (ordering of methods, near vs far, "
              "size of CoFF's gain) is comparable, not the absolute values.", ""]
    lines += [protocol_note(summary), ""]

    lines += ["## Per-frame improvement over single-vehicle detection", "",
              "Per frame and bin: (recall of the method − recall of ego) / recall of ego, in %. Frames where ego "
              "detects none of the bin's cars (or the bin has none) are left out; *n* in the legend.", "",
              _img(figs, "cdf_improvement", out, "CDF of improvement")]
    rows = []
    for m, blocks in summary["per_frame_improvement_over_ego_pct"].items():
        rows.append([m] + [_num(blocks[b].get(q)) for b in BINS for q in ("p20", "median", "p80")]
                    + [blocks["near"].get("n", 0), blocks["far"].get("n", 0)])
    lines += [_md_table(["method"] + [f"{b} {q}" for b in BINS for q in ("p20", "median", "p80")] + ["n near", "n far"],
                        rows), "",
              "Paper: near, CoFF ≥ 65% improvement for 80% of cases vs about 32% for F-Cooper; far, about 120% "
              "over 80% of cases for CoFF vs ≤ 40% for 90% of cases for F-Cooper.", "",
              "The relative improvement is undefined where ego finds nothing, which drops many far bins; the gain "
              "in percentage points keeps every frame:", "", _img(figs, "cdf_gain_points", out, "CDF of gain")]
    rows = [[m] + [_num(blocks[b].get(q)) for b in BINS for q in ("p20", "median", "p80")]
            + [blocks["near"].get("n", 0), blocks["far"].get("n", 0)]
            for m, blocks in summary["per_frame_gain_over_ego_points"].items()]
    lines += [_md_table(["method"] + [f"{b} {q} (pp)" for b in BINS for q in ("p20", "median", "p80")]
                        + ["n near", "n far"], rows), ""]

    lines += ["## Detection range", "", _img(figs, "cdf_range", out, "CDF of detection range"),
              _img(figs, "by_distance", out, "recall by distance")]
    rows = [[m, _num(r["max_m"]), _num(r["p95_m"]), _pct(r["near_share"]), _num(r["recall_below_50pct_from_m"], 0),
             r["detected"]] for m, r in summary["detection_range"].items()]
    lines += [_md_table(["method", "max range (m)", "95th pct (m)", "share < 20 m (%)",
                         "recall < 50% from (m)", "cars detected"], rows), "",
              "Paper: F-Cooper's maximum detection range is about 35 m with 83% of its detections within 20 m; "
              "CoFF reaches 50 m with 61% within 20 m.", ""]

    lines += ["## Confidence threshold 0.3 vs 0.5", "", _img(figs, "thresholds", out, "thresholds"),
              _img(figs, "pr_curves", out, "PR curves")]
    rows = []
    for m, by_t in summary["thresholds"].items():
        for t, blocks in by_t.items():
            rows.append([m, t] + [f"{_pct(blocks[b]['precision'])} / {_pct(blocks[b]['recall'])}" for b in (*BINS, "all")])
    lines += [_md_table(["method", "confidence", "near P / R (%)", "far P / R (%)", "all P / R (%)"], rows), "",
              "Paper (a table left commented out in its source, \"precision\" near / far): F-Cooper 54.4 / 23.7 at 0.5 "
              "and 69.2 / 35.5 at 0.3; CoFF 75.4 / 59.7 at 0.5 and 81.6 / 67.2 at 0.3 — CoFF is less sensitive to "
              "the threshold.", ""]

    if summary["senders"]:
        lines += ["## Number of senders", "", _img(figs, "senders", out, "senders")]
        rows = []
        for n, block in sorted(summary["senders"].items(), key=lambda kv: int(kv[0])):
            for m in ("ego", "fcooper", "coff"):
                b = block[m]
                rows.append([n, block["frames"], m, _pct(b["near"]["recall"]), _pct(b["far"]["recall"]),
                             _pct(b["all"]["ap"])])
        lines += [_md_table(["senders", "frames (>= n senders)", "method", "recall near", "recall far", "AP"], rows),
                  "", "The *n* nearest senders are fused; each row is evaluated on the frames that have at least "
                  "*n* senders, so rows with different *n* cover different frames.", ""]

    bw = summary["bandwidth"]
    lines += ["## Bandwidth", "", _img(figs, "bandwidth", out, "bandwidth"),
              f"Mean payload the receiver gets per frame ({bw['mean_senders_per_frame']:.2f} senders on average), "
              f"against the 27 Mbit/s link at 10 Hz = {bandwidth.LINK_BUDGET_BYTES:,} bytes per frame. Feature methods "
              f"are counted as {FEATURE_ENCODING_TEXT.get(bw['feature_encoding'], bw['feature_encoding'])}; late "
              "fusion sends 8 float32 per box (every box the sender decodes above the cache threshold 0.05); "
              "Cooper sends every raw point as 4 float32. The `map as ...` rows are the same maps under other "
              "encodings (dense: every cell; sparse: flat cell index + C values per non-empty cell).", ""]
    def fits(flag: bool) -> str:
        return "yes" if flag else "**no**"

    rows = []
    per_sender, fits_sender = bw["per_sender_message"], bw["fits_budget_per_sender"]
    for m, v in bw["per_method"].items():
        ap = summary["methods"].get(m, {}).get("all", {}).get("all", {}).get("ap")
        rows.append([m, f"{v:,.0f}", f"{bandwidth.megabits(v):.3f}", fits(bw["fits_budget"][m]),
                     f"{per_sender[m]:,.0f}", fits(fits_sender[m]), _pct(ap)])
    for k, v in bw["encodings"].items():
        rows.append([f"map as {k}", f"{v:,.0f}", f"{bandwidth.megabits(v):.3f}", fits(bw["fits_budget"][k]),
                     f"{per_sender[f'map {k}']:,.0f}", fits(fits_sender[f"map {k}"]), ""])
    lines += [_md_table(["payload", "bytes / frame (all senders)", "Mbit / frame", "frame fits 2.7 Mbit",
                         "bytes / sender message", "message fits 2.7 Mbit", "AP@0.5 (%)"], rows), "",
              "\"Frame fits\" assumes one 27 Mbit/s channel shared by every sender; \"message fits\" gives each "
              "sender its own link.", ""]

    sens = summary["sensitivity"]
    if sens.get("y") or sens.get("x"):
        lines += ["## Sensitivity of CoFF", "", _img(figs, "sensitivity_y", out, "sensitivity to Y")]
        for group, title in (("y", "enhancement Y"), ("x", "X constants (one at a time)")):
            rows = [[label, _pct(b["all"]["ap"]), _pct(b["near"]["recall"]), _pct(b["far"]["recall"]),
                     _pct(b["all"]["precision"])] for label, b in sens.get(group, {}).items()]
            if rows:
                lines += [f"### {title}", "", _md_table(["setting", "AP", "recall near", "recall far", "precision"], rows), ""]
        lines += ["Paper: Y = 2 or 3 suits 16-beam data; Y > 5 over-enhances and adds false detections.", ""]

    sd = summary["s_distribution"]
    if sd:
        lines += ["## The similarity S on this data (both readings)", "", _img(figs, "s_distribution", out, "S"),
                  "The paper writes S = ‖F1 − F2‖ / (W·H) but describes it as the average L2 distance between "
                  "corresponding features; both readings are measured (fusion `s_mode`).", ""]
        rows = []
        for mode, block in sd.items():
            s, x, share = block["S"], block["X"], block["branch_share"]
            rows.append([mode, s.get("n", 0), _num(s.get("p10"), 4), _num(s.get("median"), 4), _num(s.get("p90"), 4),
                         _pct(share["S<t1"]), _pct(share["t1<=S<t2"]), _pct(share["S>=t2"]),
                         _num(x.get("median"), 3)])
        lines += [_md_table(["s_mode", "n", "S p10", "S median", "S p90", "S < t1 (%)", "t1 <= S < t2 (%)",
                             "S >= t2 (%)", "X median"], rows), ""]
        rows = [[label, _pct(b["all"]["ap"]), _pct(b["near"]["recall"]), _pct(b["far"]["recall"])]
                for label, b in summary["s_mode"].items()]
        lines += [_md_table(["CoFF with", "AP", "recall near", "recall far"], rows), ""]

    bev = [k for k in figs if k.startswith("bev_") or k.startswith("heatmap_")]
    if bev:
        lines += ["## Bird's-eye views and feature maps", "",
                  "The first frame (with a sender) of each scenario kind — not hand-picked. Green: counted ground "
                  "truth; red: predictions with confidence ≥ 0.5; magenta outline: the senders' overlap region; "
                  "dashed circle: 20 m. Heatmaps: max over the channels, shared colour scale, cyan = overlap.", ""]
        lines += [_img(figs, k, out, k) for k in bev]
    lines += ["## Files", "", "`metrics.json` holds every number above (schema: docs/report-format.md).", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def write_outputs(run: ExperimentRun, summary: dict, cfg: EvalConfig, out: Path) -> dict[str, Path]:
    """metrics.json, the figures and report.md into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"metrics": write_metrics(summary, out / "metrics.json")}
    figs = make_figures(run, summary, cfg, out / "figures")
    paths["report"] = write_report(summary, figs, out)
    paths.update(figs)
    return paths


# ----------------------------------------------------------------------------- entry points

def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when available, else 'cpu' (:func:`coff.model.device.resolve_device`)."""
    from coff.model.device import resolve_device as resolve

    return resolve(device)


def evaluate_split(data: Path, split: str = "test", weights: str = "fcooper", out: Path = Path("report"),
                   trained_weights: str | None = None, fusion_cfg=None, cfg: EvalConfig | None = None,
                   device: str = "auto", max_frames: int | None = None, progress: bool = True,
                   protocol: str = "per-method", weights_dir: Path | None = None,
                   align: str | None = None, format: str = "auto", ego: int | None = None,
                   perturbation=None, defence=None, skip_first: int = 0) -> tuple[dict, dict]:
    """Load the protocol's weights, run every method on ``data/split``, write metrics.json, figures, report.md.

    ``protocol`` "per-method": each method on its own weights (``weights_dir`` or the shipped ones);
    "paper": ``weights`` for every method, ``trained_weights`` as the CoFF-trained column.
    ``format`` / ``ego`` open the split as :func:`coff.data.datasets.open_dataset` does.
    ``perturbation`` (:class:`coff.channel.perturb.Perturbation`) changes what the receiver gets;
    ``defence`` (:class:`coff.fusion.defence.DefenceConfig`; None = the default, on) checks it;
    ``skip_first`` leaves out each scenario's first frames (those without the history a delay needs).
    """
    import itertools

    import dataclasses

    from coff.channel.perturb import Perturbation, count_frames, perturbed_frames
    from coff.data.datasets import open_dataset
    from coff.fusion.defence import DefenceConfig
    from coff.eval.experiments import read_lidars, run_experiments, summarize
    from coff.eval.protocols import load_weight_set
    from coff.fusion.config import FusionConfig

    device = resolve_device(device)
    cfg = cfg or EvalConfig()
    fusion_cfg = fusion_cfg or FusionConfig()
    dataset = open_dataset(data, split, format=format, ego=ego)
    if len(dataset) == 0:
        raise FileNotFoundError(f"no frames in {Path(data) / split}")
    weight_set, weights_context = load_weight_set(protocol, weights, trained_weights, weights_dir, device, align)
    perturbation = perturbation or Perturbation()
    defence = DefenceConfig() if defence is None else defence
    available = count_frames(dataset, skip_first)
    n = available if max_frames is None else min(max_frames, available)
    if n == 0:
        raise FileNotFoundError(f"no frames in {Path(data) / split} with {skip_first} earlier frames")
    frames = itertools.islice(perturbed_frames(dataset, perturbation, skip_first), n)
    run = run_experiments(weight_set, frames, fusion_cfg, cfg, lidar_of=read_lidars(data, split, dataset.scenarios()),
                          n_frames=n, progress=progress, perturbation=perturbation, defence=defence)
    context = {"data": str(data), "split": split, **weights_context, "device": device,
               "perturbation": perturbation.to_dict(), "defence": dataclasses.asdict(defence),
               "skip_first": skip_first, "attack_targets": perturbation.targets()}
    summary = summarize(run, cfg, fusion_cfg, context)
    return summary, write_outputs(run, summary, cfg, out)
