"""Writing the evaluation: metrics.json, the figures, and report.md mirroring the paper.

:func:`write_outputs` is what ``coff eval`` and ``coff demo`` call; :func:`main_table` is the text
table printed to stdout.  The schema of metrics.json is documented in docs/report-format.md.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from coff.eval import bandwidth
from coff.eval.figures import make_figures
from coff.eval.records import BINS, KINDS, EvalConfig, ExperimentRun

PAPER_LIDAR = {"multilane": "hdl64", "intersection": "vlp16", "parking": "vlp16"}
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
    "sparse16": "cell-sparse fp16 maps (a bitmap of the cells + C fp16 values per non-empty cell; coff.v2v absent)",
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


# ----------------------------------------------------------------------------- markdown

def _img(figs: dict, name: str, out: Path, alt: str) -> str:
    if name not in figs:
        return ""
    return f"![{alt}]({Path(figs[name]).relative_to(out).as_posix()})\n"


PROTOCOL_TEXT = {
    "per-method": "every method runs on weights trained with its own fusion in the loop (late fusion on the "
                  "ego weights), fed the senders' whole maps",
    "paper": "one extractor, trained once, runs every method; fusion is applied at inference; scored in the "
             "paper's front region unless --region says otherwise",
    "broadcast": "every method runs on the weights trained with its own fusion in the loop, fed the V2V nodes' "
                 "message",
}


def weights_table(summary: dict) -> str:
    """Which weights ran each method: one row per method, with the detector's alignment and training split."""
    config = summary.get("config", {})
    weights = config.get("weights")
    if not isinstance(weights, dict):
        return ""
    rows = [[f"`{m}`", f"`{weights[k]['source']}`", f"`{weights[k]['model_id']}`", weights[k]["align"],
             weights[k]["split"]] for m, k in config.get("method_weights", {}).items() if k in weights]
    return _md_table(["method", "weights", "model id", "sender alignment", "trained on split"], rows)


def protocol_note(summary: dict) -> str:
    """The protocol in one sentence."""
    protocol = summary.get("config", {}).get("protocol")
    if protocol not in PROTOCOL_TEXT:
        return "Protocol: not recorded."
    return f"Protocol `{protocol}`: {PROTOCOL_TEXT[protocol]}."


def channel_note(config: dict) -> str:
    """The channel and the defence in one sentence (``config.perturbation`` / ``config.defence``)."""
    p = config.get("perturbation")
    effects = []
    if p:
        if any(p["pose_noise"]):
            effects.append(f"pose noise σ {p['pose_noise'][0]:g} m / {p['pose_noise'][1]:g}°")
        if any(p["pose_bias"]):
            effects.append(f"pose bias {p['pose_bias'][0]:g} m / {p['pose_bias'][1]:g}°")
        if p["delay_ms"]:
            effects.append(f"delay {p['delay_ms']:g} ms")
        if p["drop"]:
            effects.append(f"message loss {100 * p['drop']:g} %")
        if p["attack"]:
            effects.append(f"attack `{p['attack']}` by the nearest sender")
    channel = "perfect" if not effects else ", ".join(effects) + f" (seed {p['seed']})"
    defence = config.get("defence")
    guard = "not recorded" if defence is None else ("on (agreement gate, map density check, free-space box check)"
                                                    if defence.get("enabled") else "off")
    return f"Channel: {channel}. Receiver's defence: {guard}."


def header_section(summary: dict) -> list[str]:
    """What was evaluated, in words: data, protocol and weights, matching, channel."""
    cfg = summary["config"]
    lines = ["# coff evaluation report", "",
             f"Data `{cfg.get('data', '?')}`, split `{cfg.get('split', '?')}`: {summary['counts']['all']['frames']} "
             f"frames, evaluated in {cfg['seconds']} s.", "", protocol_note(summary), ""]
    table = weights_table(summary)
    lines += [table, ""] if table else []
    lines += [f"Matching: {cfg['eval']['iou'].upper()} IoU ≥ {cfg['iou_threshold']}, confidence ≥ "
              f"{cfg['score_threshold']} for precision and recall; AP: all-point VOC interpolation over every "
              f"score ≥ {cfg['eval']['cache_score_threshold']:g}, the detections of the whole split sorted together.",
              "", channel_note(cfg), ""]
    notes = [f"> Note: {note}" for note in cfg.get("notes", [])]
    return lines + (notes + [""] if notes else [])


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


def gt_section(summary: dict) -> list[str]:
    cfg, counts = summary["config"], summary["counts"]
    lines = ["## Which ground truth counts", "", _gt_rule_text(cfg["eval"]),
             f"Near/far split at {cfg['eval']['near_far_m']:g} m from the receiver.", ""]
    rows = [[_row_label(summary, k), c["frames"], c.get("scenarios", ""), _senders_cell(c), c["in_range"], c["counted"],
             c["excluded_few_points"], c["near"], c["far"]] for k, c in counts.items() if c.get("frames")]
    return lines + [_md_table(["scenario", "frames", "scenarios", "frames by senders used", "GT in range",
                               "GT counted", "excluded", "near", "far"], rows), ""]


def visibility_section(summary: dict) -> list[str]:
    """Who sees each car: coverage of the sender-only cars, and every method's AP on each side of the split."""
    from coff.eval.reproduce import coverage_table, visibility_table

    if not summary.get("by_receiver_visibility"):
        return []
    return ["## Who sees each car", "",
            "Counted cars the receiver has no point on can only come from a sender. The first table gives how "
            "many of them lie inside the grid of a sender that sees them (what its map and its boxes can carry); "
            "the second, each method's AP@0.5 on the cars the receiver sees and on those only a sender sees, "
            "by the senders' heading relative to the receiver.", "",
            coverage_table(summary), "", visibility_table(summary), ""]


def paper_section(summary: dict) -> list[str]:
    return ["## The paper's table", "", PAPER_METRIC_NOTE, "",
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


def _quantile_rows(blocks_by_method: dict) -> list[list]:
    return [[m] + [_num(blocks[b].get(q)) for b in BINS for q in ("p20", "median", "p80")]
            + [blocks["near"].get("n", 0), blocks["far"].get("n", 0)] for m, blocks in blocks_by_method.items()]


def per_frame_section(summary: dict, figs: dict, out: Path) -> list[str]:
    quantiles = [f"{b} {q}" for b in BINS for q in ("p20", "median", "p80")]
    return ["## Per-frame improvement over single-vehicle detection", "",
            "Per frame and bin: (recall of the method − recall of ego) / recall of ego, in %. Frames where ego "
            "detects none of the bin's cars (or the bin has none) are left out; *n* in the legend.", "",
            _img(figs, "cdf_improvement", out, "CDF of improvement"),
            _md_table(["method"] + quantiles + ["n near", "n far"],
                      _quantile_rows(summary["per_frame_improvement_over_ego_pct"])), "",
            "Paper: near, CoFF ≥ 65% improvement for 80% of cases vs about 32% for F-Cooper; far, about 120% "
            "over 80% of cases for CoFF vs ≤ 40% for 90% of cases for F-Cooper.", "",
            "The relative improvement is undefined where ego finds nothing, which drops many far bins; the gain "
            "in percentage points keeps every frame:", "", _img(figs, "cdf_gain_points", out, "CDF of gain"),
            _md_table(["method"] + [f"{q} (pp)" for q in quantiles] + ["n near", "n far"],
                      _quantile_rows(summary["per_frame_gain_over_ego_points"])), ""]


def range_section(summary: dict, figs: dict, out: Path) -> list[str]:
    rows = [[m, _num(r["max_m"]), _num(r["p95_m"]), _pct(r["near_share"]), _num(r["recall_below_50pct_from_m"], 0),
             r["detected"]] for m, r in summary["detection_range"].items()]
    return ["## Detection range", "", _img(figs, "cdf_range", out, "CDF of detection range"),
            _img(figs, "by_distance", out, "recall by distance"),
            _md_table(["method", "max range (m)", "95th pct (m)", "share < 20 m (%)", "recall < 50% from (m)",
                       "cars detected"], rows), "",
            "Paper: F-Cooper's maximum detection range is about 35 m with 83% of its detections within 20 m; "
            "CoFF reaches 50 m with 61% within 20 m.", ""]


def threshold_section(summary: dict, figs: dict, out: Path) -> list[str]:
    rows = [[m, t] + [f"{_pct(blocks[b]['precision'])} / {_pct(blocks[b]['recall'])}" for b in (*BINS, "all")]
            for m, by_t in summary["thresholds"].items() for t, blocks in by_t.items()]
    return ["## Confidence threshold 0.3 vs 0.5", "", _img(figs, "thresholds", out, "thresholds"),
            _img(figs, "pr_curves", out, "PR curves"),
            _md_table(["method", "confidence", "near P / R (%)", "far P / R (%)", "all P / R (%)"], rows), "",
            "Paper (a table left commented out in its source, \"precision\" near / far): F-Cooper 54.4 / 23.7 at 0.5 "
            "and 69.2 / 35.5 at 0.3; CoFF 75.4 / 59.7 at 0.5 and 81.6 / 67.2 at 0.3 — CoFF is less sensitive to "
            "the threshold.", ""]


def senders_section(summary: dict, figs: dict, out: Path) -> list[str]:
    if not summary["senders"]:
        return []
    rows = [[n, block["frames"], m, _pct(block[m]["near"]["recall"]), _pct(block[m]["far"]["recall"]),
             _pct(block[m]["all"]["ap"])]
            for n, block in sorted(summary["senders"].items(), key=lambda kv: int(kv[0])) for m in ("ego", "fcooper", "coff")]
    return ["## Number of senders", "", _img(figs, "senders", out, "senders"),
            _md_table(["senders", "frames (>= n senders)", "method", "recall near", "recall far", "AP"], rows),
            "", "The *n* nearest senders are fused; each row is evaluated on the frames that have at least "
            "*n* senders, so rows with different *n* cover different frames.", ""]


def _fits(flag: bool) -> str:
    return "yes" if flag else "**no**"


def bandwidth_section(summary: dict, figs: dict, out: Path) -> list[str]:
    bw = summary["bandwidth"]
    per_sender, fits_sender = bw["per_sender_message"], bw["fits_budget_per_sender"]
    rows = [[m, f"{v:,.0f}", f"{bandwidth.megabits(v):.3f}", _fits(bw["fits_budget"][m]), f"{per_sender[m]:,.0f}",
             _fits(fits_sender[m]), _pct(summary["methods"].get(m, {}).get("all", {}).get("all", {}).get("ap"))]
            for m, v in bw["per_method"].items()]
    rows += [[f"map as {k}", f"{v:,.0f}", f"{bandwidth.megabits(v):.3f}", _fits(bw["fits_budget"][k]),
              f"{per_sender[f'map {k}']:,.0f}", _fits(fits_sender[f"map {k}"]), ""] for k, v in bw["encodings"].items()]
    return ["## Bandwidth", "", _img(figs, "bandwidth", out, "bandwidth"),
            f"Mean payload the receiver gets per frame ({bw['mean_senders_per_frame']:.2f} senders on average), "
            f"against the 27 Mbit/s link at 10 Hz = {bandwidth.LINK_BUDGET_BYTES:,} bytes per frame. Feature methods "
            f"are counted as {FEATURE_ENCODING_TEXT.get(bw['feature_encoding'], bw['feature_encoding'])}; late "
            "fusion sends 8 float32 per box (every box the sender decodes above the cache threshold 0.05); "
            "Cooper sends every raw point as 4 float32. The `map as ...` rows are the same maps under other "
            "encodings (dense: every cell; sparse: a bitmap of the cells + C values per non-empty cell).", "",
            _md_table(["payload", "bytes / frame (all senders)", "Mbit / frame", "frame fits 2.7 Mbit",
                       "bytes / sender message", "message fits 2.7 Mbit", "AP@0.5 (%)"], rows), "",
            "\"Frame fits\" assumes one 27 Mbit/s channel shared by every sender; \"message fits\" gives each "
            "sender its own link.", ""]


def sensitivity_section(summary: dict, figs: dict, out: Path) -> list[str]:
    sens = summary["sensitivity"]
    if not (sens.get("y") or sens.get("x")):
        return []
    lines = ["## Sensitivity of CoFF", "", _img(figs, "sensitivity_y", out, "sensitivity to Y")]
    for group, title in (("y", "enhancement Y"), ("x", "X constants (one at a time)")):
        rows = [[label, _pct(b["all"]["ap"]), _pct(b["near"]["recall"]), _pct(b["far"]["recall"]),
                 _pct(b["all"]["precision"])] for label, b in sens.get(group, {}).items()]
        if rows:
            lines += [f"### {title}", "", _md_table(["setting", "AP", "recall near", "recall far", "precision"], rows), ""]
    return lines + ["Paper: Y = 2 or 3 suits 16-beam data; Y > 5 over-enhances and adds false detections.", ""]


def s_section(summary: dict, figs: dict, out: Path) -> list[str]:
    sd = summary["s_distribution"]
    if not sd:
        return []
    rows = []
    for mode, block in sd.items():
        s, x, share = block["S"], block["X"], block["branch_share"]
        rows.append([mode, s.get("n", 0), _num(s.get("p10"), 4), _num(s.get("median"), 4), _num(s.get("p90"), 4),
                     _pct(share["S<t1"]), _pct(share["t1<=S<t2"]), _pct(share["S>=t2"]), _num(x.get("median"), 3)])
    modes = [[label, _pct(b["all"]["ap"]), _pct(b["near"]["recall"]), _pct(b["far"]["recall"])]
             for label, b in summary["s_mode"].items()]
    return ["## The similarity S on this data (both readings)", "", _img(figs, "s_distribution", out, "S"),
            "The paper writes S = ‖F1 − F2‖ / (W·H) but describes it as the average L2 distance between "
            "corresponding features; both readings are measured (fusion `s_mode`).", "",
            _md_table(["s_mode", "n", "S p10", "S median", "S p90", "S < t1 (%)", "t1 <= S < t2 (%)", "S >= t2 (%)",
                       "X median"], rows), "",
            _md_table(["CoFF with", "AP", "recall near", "recall far"], modes), ""]


def showcase_section(figs: dict, out: Path) -> list[str]:
    bev = [k for k in figs if k.startswith("bev_") or k.startswith("heatmap_")]
    if not bev:
        return []
    return ["## Bird's-eye views and feature maps", "",
            "The first frame (with a sender) of each scenario kind — not hand-picked. Green: counted ground "
            "truth; red: predictions with confidence ≥ 0.5; magenta outline: the senders' overlap region; "
            "dashed circle: 20 m. Heatmaps: max over the channels, shared colour scale, cyan = overlap.", "",
            *[_img(figs, k, out, k) for k in bev]]


def write_report(summary: dict, figs: dict[str, Path], out: Path) -> Path:
    """report.md: the tables and figures, in the order of the paper's experiment section."""
    out = Path(out)
    lines = header_section(summary) + gt_section(summary) + paper_section(summary)
    lines += visibility_section(summary)
    for section in (per_frame_section, range_section, threshold_section, senders_section, bandwidth_section,
                    sensitivity_section, s_section):
        lines += section(summary, figs, out)
    lines += showcase_section(figs, out)
    lines += ["## Files", "", "`metrics.json` holds every number above (schema: docs/report-format.md).", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def write_outputs(run: ExperimentRun, summary: dict, cfg: EvalConfig, out: Path,
                  draw: Callable[[Sequence[Callable[[], Path]]], list[Path]] | None = None) -> dict[str, Path]:
    """metrics.json, the figures and report.md into ``out``; ``draw`` runs the figure jobs (default: here, in turn)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"metrics": write_metrics(summary, out / "metrics.json")}
    figs = make_figures(run, summary, cfg, out / "figures", draw)
    paths["report"] = write_report(summary, figs, out)
    paths.update(figs)
    return paths
