"""``coff reproduce``: every protocol (broadcast, per-method, paper) on the large test set, with intervals and the issue's targets.

Writes ``OUT/reproduce.md`` (tables) and ``OUT/targets.json`` (each target with its measured value);
each protocol's full report is in ``OUT/<protocol>/``.
"""
from __future__ import annotations

import json
from pathlib import Path

from coff.eval.protocols import TRAINED
from coff.eval.records import KINDS
from coff.fusion.pipeline import METHODS

SCENARIOS = (*KINDS, "all")
METHOD_ORDER = (*METHODS, TRAINED)
COMPARISONS = (("fcooper", "late"), ("early", "fcooper"), ("early", "late"), ("coff", "fcooper"),
               ("coff_noenh", "fcooper"), ("coff", "coff_noenh"), ("fcooper", "ego"))
EGO_NEAR_AP_TARGET = 0.85
CI_HALF_WIDTH_TARGET = 0.03


def difference(summary: dict, scenario: str, a: str, b: str) -> dict | None:
    """AP(a) − AP(b) with its paired interval, whichever order the summary stored the pair in."""
    pairs = summary.get("significance", {}).get(scenario, {})
    if f"{a} - {b}" in pairs:
        return pairs[f"{a} - {b}"]
    found = pairs.get(f"{b} - {a}")
    if found is None:
        return None
    flip = lambda v: None if v is None else -v
    interval = found.get("diff_ap_ci95")
    return {"diff_ap": flip(found.get("diff_ap")), "significant": found.get("significant"),
            "diff_ap_ci95": None if not interval else [-interval[1], -interval[0]]}


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def _interval(block: dict, key: str) -> str:
    ci = block.get(f"{key}_ci95")
    return f"{_pct(block.get(key))} [{_pct(ci[0])}, {_pct(ci[1])}]" if ci else _pct(block.get(key))


def _table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def metric_table(summary: dict, key: str) -> str:
    methods = [m for m in METHOD_ORDER if m in summary["methods"]]
    rows = [[m] + [_interval(summary["methods"][m][s]["all"], key) for s in SCENARIOS] for m in methods]
    return _table(["method", *SCENARIOS], rows)


def comparison_table(summary: dict) -> str:
    rows = []
    for a, b in COMPARISONS:
        for s in SCENARIOS:
            d = difference(summary, s, a, b)
            if d is None or d.get("diff_ap") is None:
                continue
            ci = d.get("diff_ap_ci95")
            verdict = "–" if d["significant"] is None else ("yes" if d["significant"] else "no")
            rows.append([f"{a} − {b}", s, f"{100 * d['diff_ap']:+.1f}",
                         f"[{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]" if ci else "–", verdict])
    return _table(["a − b", "scenario", "ΔAP (points)", "95 % interval", "significant"], rows)


def heading_table(summary: dict) -> str:
    """AP@0.5 per bin of the senders' largest relative heading (frames with senders only)."""
    by = summary.get("by_relative_heading", {})
    methods = [m for m in METHOD_ORDER if m in by]
    if not methods:
        return ""
    bins = by[methods[0]]
    rows = [[b["label"], str(b["frames"])] + [_pct(by[m][k]["ap"]) for m in methods] for k, b in enumerate(bins)]
    return _table(["|relative heading|", "frames", *methods], rows)


def visibility_table(summary: dict) -> str:
    """AP@0.5 on the cars the receiver sees and on those only a sender sees, overall and at 60-120 degrees."""
    by = summary.get("by_receiver_visibility", {})
    if not by:
        return ""
    methods = [m for m in METHOD_ORDER if m in by["sender_only"]]
    rows = []
    for subset, label in (("receiver_sees", "the receiver has points on"), ("sender_only", "only a sender sees")):
        blocks = by[subset]
        rows.append([label, "all", str(blocks[methods[0]]["all"]["gt"])] + [_pct(blocks[m]["all"]["ap"]) for m in methods])
        for k, b in enumerate(blocks[methods[0]]["by_relative_heading"]):
            rows.append([label, b["label"], str(b["gt"])] + [_pct(blocks[m]["by_relative_heading"][k]["ap"])
                                                             for m in methods])
    return _table(["cars", "|relative heading|", "cars counted", *methods], rows)


def coverage_table(summary: dict) -> str:
    """Per scenario: the counted cars only a sender sees, and the share of them inside that sender's map."""
    cov = summary.get("sender_map_coverage", {})
    rows = [[kind, str(c["sender_only"]), str(c["in_sender_map"]), _pct(c["share"])]
            for kind, c in cov.items() if c["sender_only"]]
    return _table(["scenario", "cars only a sender sees", "inside that sender's map", "share"], rows) if rows else ""


def targets(summary: dict) -> dict:
    """The issue's targets on one protocol's summary: value, and whether it is met."""
    out = {}
    for a, b in (("fcooper", "late"), ("early", "fcooper")):
        for s in SCENARIOS:
            d = difference(summary, s, a, b)
            if d is None or d.get("diff_ap") is None:
                continue
            ci = d["diff_ap_ci95"]
            out[f"{a} >= {b} ({s})"] = {"diff_ap": d["diff_ap"], "diff_ap_ci95": ci, "met": d["diff_ap"] >= 0,
                                        "significantly_below": bool(ci and ci[1] < 0)}
    ego = summary.get("ego_receiver_visible", {}).get("multilane", {}).get("near", {})
    out["ego near AP, multilane, >= 5 receiver points"] = {
        "ap": ego.get("ap"), "target": EGO_NEAR_AP_TARGET, "met": ego.get("ap") is not None and ego["ap"] >= EGO_NEAR_AP_TARGET}
    for m in METHOD_ORDER:
        block = summary["methods"].get(m, {}).get("all", {}).get("all")
        if not block or not block.get("ap_ci95"):
            continue
        half = (block["ap_ci95"][1] - block["ap_ci95"][0]) / 2
        out[f"CI half-width, {m}"] = {"half_width": half, "target": CI_HALF_WIDTH_TARGET,
                                      "met": half <= CI_HALF_WIDTH_TARGET + 1e-9}
    return out


def _target_rows(found: dict) -> list[list[str]]:
    rows = []
    for name, t in found.items():
        if "diff_ap" in t:
            ci = t["diff_ap_ci95"]
            value = f"{100 * t['diff_ap']:+.1f} [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]" if ci else f"{100 * t['diff_ap']:+.1f}"
        elif "ap" in t:
            value = _pct(t["ap"])
        else:
            value = f"±{100 * t['half_width']:.1f}"
        rows.append([name, value, "met" if t["met"] else "**not met**"])
    return rows


def write_reproduce_report(summaries: dict[str, dict], out: Path) -> Path:
    """reproduce.md + targets.json for the evaluated protocols."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    first = next(iter(summaries.values()))
    counts = first["counts"]
    lines = ["# coff reproduce", "",
             f"Test set: {counts['all']['frames']} frames "
             + ", ".join(f"{k} {counts[k]['frames']} ({', '.join(counts[k].get('lidar') or [])})" for k in KINDS if k in counts)
             + f"; {counts['all']['counted']} counted GT cars. AP@0.5 (BEV), recall at IoU 0.5 and confidence 0.5, "
             "with 95 % bootstrap intervals (frames resampled with replacement). Full reports: "
             + ", ".join(f"`{p}/report.md`" for p in summaries) + ".", ""]
    all_targets = {}
    for protocol, summary in summaries.items():
        config = summary["config"]
        weights = config.get("weights", {})
        lines += [f"## Protocol `{protocol}`", "",
                  "Weights: " + ", ".join(f"`{k}` = {v['source']} ({v['align']} alignment, {v['split']} split)"
                                          for k, v in weights.items()) + ".", "",
                  "### AP@0.5, all ranges", "", metric_table(summary, "ap"), "",
                  "### Recall@0.5, all ranges", "", metric_table(summary, "recall"), "",
                  "### Paired differences", "", comparison_table(summary), "",
                  "### AP@0.5 by the senders' heading relative to the receiver", "", heading_table(summary), "",
                  "### AP@0.5 by who sees the car", "", visibility_table(summary), "",
                  "### Cars only a sender sees, inside its map", "", coverage_table(summary), ""]
        found = targets(summary)
        all_targets[protocol] = found
        lines += ["### Targets", "", _table(["target", "measured", "verdict"], _target_rows(found)), ""]
    (out / "targets.json").write_text(json.dumps(all_targets, indent=1))
    path = out / "reproduce.md"
    path.write_text("\n".join(lines) + "\n")
    return path
