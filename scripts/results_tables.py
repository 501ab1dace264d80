"""The markdown tables of docs/results.md "What holds now", printed from a `coff eval` metrics.json.

    .venv/bin/python scripts/results_tables.py report/heldout_broadcast/metrics.json

Prints AP@0.5 per scenario with its 95 % interval, the paired differences (bold: the interval
excludes 0), AP on the cars the receiver sees and on those only a sender sees by relative heading,
the share of the sender-only cars inside a sender's map, and the bytes per sender.
"""
from __future__ import annotations

import json
import sys

from coff.eval.stats import pair_key

PAIRS = (("fcooper", "late"), ("coff", "late"), ("coff_noenh", "late"), ("attfuse", "late"), ("early", "fcooper"),
         ("coff", "fcooper"), ("coff_noenh", "fcooper"), ("coff", "coff_noenh"))


def pct(value) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def ap_cell(result: dict) -> str:
    low, high = result.get("ap_ci95") or (None, None)
    return pct(result["ap"]) + ("" if low is None else f" [{pct(low)}, {pct(high)}]")


def pair_difference(significance: dict, a: str, b: str) -> dict | None:
    """a − b as recorded, or b − a negated (the report keeps one order of each pair)."""
    if pair_key(a, b) in significance:
        return significance[pair_key(a, b)]
    sig = significance.get(pair_key(b, a))
    if sig is None:
        return None
    low, high = sig["diff_ap_ci95"]
    return {"diff_ap": -sig["diff_ap"], "diff_ap_ci95": [-high, -low], "significant": sig["significant"]}


def diff_cell(sig: dict | None) -> str:
    if sig is None:
        return "–"
    low, high = sig["diff_ap_ci95"]
    text = f"{100 * sig['diff_ap']:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}]"
    return f"**{text}**" if sig["significant"] else text


def ap_table(m: dict, scenarios: list[str]) -> list[str]:
    rows = ["| method | " + " | ".join(scenarios) + " |", "|---|" + "---|" * len(scenarios)]
    for method, result in m["methods"].items():
        rows.append(f"| {method} | " + " | ".join(ap_cell(result[s]["all"]) for s in scenarios) + " |")
    return rows


def difference_table(m: dict, scenarios: list[str]) -> list[str]:
    order = ["all"] + [s for s in scenarios if s != "all"]
    rows = ["| a − b | " + " | ".join(order) + " |", "|---|" + "---|" * len(order)]
    for a, b in PAIRS:
        cells = [diff_cell(pair_difference(m["significance"].get(s, {}), a, b)) for s in order]
        rows.append(f"| {a} − {b} | " + " | ".join(cells) + " |")
    return rows


def visibility_table(m: dict) -> list[str]:
    vis = m["by_receiver_visibility"]
    methods = list(next(iter(vis.values())))
    rows = ["| cars | relative heading | cars counted | " + " | ".join(methods) + " |",
            "|---|---|---|" + "---|" * len(methods)]
    for kind, title in (("receiver_sees", "the receiver has points on"), ("sender_only", "only a sender sees")):
        first = vis[kind][methods[0]]
        rows.append(f"| {title} | all | {first['all']['gt']} | "
                    + " | ".join(pct(vis[kind][k]["all"]["ap"]) for k in methods) + " |")
        for i, bin_ in enumerate(first["by_relative_heading"]):
            if bin_["gt"]:
                cells = [pct(vis[kind][k]["by_relative_heading"][i]["ap"]) for k in methods]
                rows.append(f"| {title} | {bin_['label']} | {bin_['gt']} | " + " | ".join(cells) + " |")
    return rows


def coverage_row(m: dict, scenarios: list[str]) -> list[str]:
    cov = m["sender_map_coverage"]
    cells = [f"{100 * cov[s]['share']:.1f} % ({cov[s]['in_sender_map']} / {cov[s]['sender_only']})"
             for s in scenarios if s in cov]
    return ["| sender-only cars inside a sender's map | " + " | ".join(cells) + " |"]


def main(path: str) -> int:
    m = json.loads(open(path).read())
    scenarios = list(next(iter(m["methods"].values())))
    per_sender = m["bandwidth"]["per_sender_message"]
    print(f"message {m['config']['eval']['message']}, region {m['config']['eval']['region']}, "
          f"{m['config']['seconds']:.0f} s\n")
    for table in (ap_table(m, scenarios), difference_table(m, scenarios), visibility_table(m),
                  coverage_row(m, scenarios)):
        print("\n".join(table) + "\n")
    print("bytes per sender: " + ", ".join(f"{k} {v:,.0f}" for k, v in per_sender.items()
                                           if k in ("late", "early", "fcooper", "map dense32")))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
