"""``coff robustness``: AP of every method against each channel perturbation, with and without the defence.

Two passes per setting over the same frames (each scenario's first ``skip`` frames are left out so
that a 300 ms delay has its history); every setting's full ``metrics.json`` is kept under
``OUT/<sweep>/<level>/``.  The defence's effect comes from the same pass: each cooperative method's
boxes are scored with the defence and, in a second pass, without it (the defence drops senders
before fusion, which one pass cannot undo).  Writes
``OUT/robustness.md``, ``OUT/robustness.json`` and one PNG per sweep.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import time
from pathlib import Path

import numpy as np

from coff.channel.perturb import Perturbation, count_frames, perturbed_frames
from coff.eval.experiments import run_experiments
from coff.eval.records import EvalConfig
from coff.eval.summaries import summarize, target_hit_rate, undefended_records
from coff.fusion.defence import DefenceConfig
from coff.fusion.pipeline import METHODS

COOPERATIVE = tuple(m for m in METHODS if m != "ego")
NOISE = (0.0, 0.2, 0.4, 0.6)
SWEEPS: dict[str, list[tuple[str, dict]]] = {
    "pose_noise": [(f"{s:g} m / {s:g} deg", {"pose_noise": (s, s)}) for s in NOISE],
    "pose_bias": [(f"{s:g} m / {s:g} deg", {"pose_bias": (s, s)}) for s in (0.0, 0.3, 0.6)],
    "delay": [(f"{d} ms", {"delay_ms": float(d)}) for d in (0, 100, 200, 300)],
    "loss": [(f"p = {p:g}", {"drop": p}) for p in (0.0, 0.1, 0.3, 0.5)],
    "attack": [("none", {})] + [(a, {"attack": a}) for a in ("pgd", "spoof", "erase", "replay")],
}
HISTORY = 3  # frames each scenario keeps back: the 300 ms of the longest delay and of replay


def run_sweeps(dataset, weight_set, out: Path, cfg: EvalConfig, fusion_cfg, context: dict,
               sweeps: dict = SWEEPS, seed: int = 0, defence: DefenceConfig | None = None,
               max_frames: int | None = None, progress: bool = True) -> dict:
    """Every setting of ``sweeps`` on ``dataset``: ``{sweep: [{"label", "metrics", "ap", ...}]}`` and the
    erase attack's success rate (measured against the clean setting's pass)."""
    defence = defence or DefenceConfig()
    available = count_frames(dataset, HISTORY)
    n = available if max_frames is None else min(max_frames, available)
    if n == 0:
        raise FileNotFoundError(f"no frames with {HISTORY} earlier ones in {dataset.split_dir} (robustness needs "
                                f"scenarios of at least {HISTORY + 1} frames)")
    results: dict = {}
    cache: dict = {}  # the clean setting appears in several sweeps: run it once
    for sweep, levels in sweeps.items():
        for label, fields in levels:
            p = Perturbation(seed=seed, **fields)
            if p not in cache:
                cache[p] = _one_setting(dataset, weight_set, p, defence, cfg, fusion_cfg, context, n,
                                        out / sweep / _slug(label), progress)
            results.setdefault(sweep, []).append({"label": label, **cache[p][0]})
    clean = cache.get(Perturbation(seed=seed))
    erase = next((row for row in results.get("attack", []) if row["label"] == "erase"), None)
    return {"frames": n, "skip_first": HISTORY, "seed": seed, "defence": dataclasses.asdict(defence),
            "sweeps": results, "erase_success": erase_success(erase, clean[1], cfg) if clean and erase else {}}


def _pass(dataset, weight_set, p: Perturbation, defence: DefenceConfig, cfg: EvalConfig, fusion_cfg, context: dict,
          n: int, progress: bool, path: Path):
    """One pass over the frames under ``p``: (its run, its summary, written to ``path``)."""
    from coff.eval.report import write_metrics

    frames = itertools.islice(perturbed_frames(dataset, p, HISTORY), n)
    run = run_experiments(weight_set, frames, fusion_cfg, cfg, n_frames=n, progress=progress, perturbation=p,
                          defence=defence)
    summary = summarize(run, cfg, fusion_cfg, {**context, "perturbation": p.to_dict(),
                                               "defence": dataclasses.asdict(defence), "skip_first": HISTORY,
                                               "attack_targets": p.targets()})
    write_metrics(summary, path)
    return run, summary


def _one_setting(dataset, weight_set, p: Perturbation, defence: DefenceConfig, cfg: EvalConfig, fusion_cfg,
                 context: dict, n: int, out: Path, progress: bool) -> tuple[dict, list]:
    """(the setting's row, its defended records): the defended pass and, when the defence is on, a pass
    without it (the gate and the map check drop senders before fusion, which one pass cannot undo)."""
    start = time.perf_counter()
    run, summary = _pass(dataset, weight_set, p, defence, cfg, fusion_cfg, context, n, progress, out / "metrics.json")
    channel = summary["channel"]
    ap = {m: summary["methods"][m]["all"]["all"]["ap"] for m in METHODS if m in summary["methods"]}
    undefended = {m: block["undefended"]["ap"] for m, block in channel["methods"].items()}
    if defence.enabled:
        _, plain = _pass(dataset, weight_set, p, dataclasses.replace(defence, enabled=False), cfg, fusion_cfg,
                         context, n, progress, out / "no_defence" / "metrics.json")
        undefended = {m: plain["methods"][m]["all"]["all"]["ap"] for m in undefended}
    tp = {m: (summary["methods"][m]["all"]["all"]["tp"], channel["methods"][m]["undefended"]["tp"])
          for m in channel["methods"]}
    row = {"metrics": str(out / "metrics.json"), "ap": ap, "ap_undefended": undefended, "tp_defended_undefended": tp,
           "flagged": {m: b["flagged_sender_share"] for m, b in channel["methods"].items()},
           "ms_per_sender": {m: b["ms_per_sender"] for m, b in channel["methods"].items()},
           "spoof_success": channel.get("spoof_success"), "erased_recall": channel.get("erased_recall"),
           "erased_boxes": summary["config"]["attack_targets"]["erased_boxes"],
           "seconds": round(time.perf_counter() - start, 1)}
    return row, run.records


def erase_success(erase: dict, clean_records: list, cfg: EvalConfig) -> dict:
    """Share of the erased cars found on the clean channel that the attack hid, per method (defence on / off)."""
    targets, out = erase["erased_boxes"], {}
    if not targets:
        return out
    for m in METHODS:
        for key, records in (("defended", clean_records), ("undefended", undefended_records(clean_records))):
            before = target_hit_rate(records, m, targets, cfg.iou_threshold, cfg)
            after = (erase["erased_recall"] or {}).get(m, {}).get(key)
            out.setdefault(m, {})[key] = None if before in (None, 0) or after is None else 1.0 - after / before
    return out


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() or c in ".-" else "_" for c in label).strip("_")


# ----------------------------------------------------------------------------------- report

def _pct(value) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def sweep_table(rows: list[dict]) -> list[str]:
    """Markdown: one row per level, each cooperative method 'with / without' the defence, ego alone."""
    header = ["level", "ego"] + [f"{m} (defence / none)" for m in COOPERATIVE]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = [r["label"], _pct(r["ap"].get("ego"))]
        cells += [f"{_pct(r['ap'].get(m))} / {_pct(r['ap_undefended'].get(m))}" for m in COOPERATIVE]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot_sweep(rows: list[dict], title: str, path: Path) -> Path:
    """AP against the level: solid with the defence, dashed without, ego in black."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(x, [r["ap"].get("ego") or np.nan for r in rows], "k-o", lw=2, label="ego (no cooperation)")
    for i, m in enumerate(COOPERATIVE):
        colour = f"C{i}"
        ax.plot(x, [r["ap"].get(m) or np.nan for r in rows], "-o", color=colour, label=f"{m} + defence")
        ax.plot(x, [r["ap_undefended"].get(m) or np.nan for r in rows], "--", color=colour, alpha=0.7,
                label=f"{m} without")
    ax.set_xticks(x, [r["label"] for r in rows], rotation=15)
    ax.set_ylabel("AP@0.5 (BEV)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def targets(results: dict) -> list[tuple[str, bool, str]]:
    """The issue's targets: (what, met, the numbers)."""
    out = []
    for sweep in ("pose_noise", "delay", "loss"):
        worst = min(((r["ap"][m] - r["ap"]["ego"], r["label"], m) for r in results["sweeps"].get(sweep, [])
                     for m in COOPERATIVE if r["ap"].get(m) is not None and r["ap"].get("ego") is not None),
                    default=None)
        if worst:
            out.append((f"{sweep}: every cooperative method with the defence >= ego at every level", worst[0] >= 0,
                        f"smallest margin {100 * worst[0]:+.1f} points ({worst[2]}, {worst[1]})"))
    for r in results["sweeps"].get("attack", []):
        if r["label"] == "none":
            continue
        worst = min(((r["ap"][m] - r["ap"]["ego"], m) for m in COOPERATIVE if r["ap"].get(m) is not None),
                    default=None)
        if worst:
            out.append((f"attack {r['label']}: AP with the defence >= ego - 1 point", worst[0] >= -0.01,
                        f"smallest margin {100 * worst[0]:+.1f} points ({worst[1]})"))
    clean = next((r for r in results["sweeps"].get("attack", []) if r["label"] == "none"), None)
    if clean:
        flagged = max((v for v in clean["flagged"].values() if v is not None), default=0.0)
        out.append(("false rejection of honest noise-free senders <= 2 %", flagged <= 0.02,
                    f"largest share of senders flagged: {100 * flagged:.1f} %"))
        ms = max((v for v in clean["ms_per_sender"].values() if v is not None), default=0.0)
        out.append(("the defence adds <= 10 ms per sender", ms <= 10.0, f"largest mean: {ms:.1f} ms per sender"))
    return out


def write_robustness_report(results: dict, out: Path, context: dict) -> Path:
    out = Path(out)
    lines = ["# Robustness of cooperative detection", "",
             f"Data `{context.get('data')}` split `{context.get('split')}`: {results['frames']} frames (each "
             f"scenario's first {results['skip_first']} frames held back as the history of delay and replay); "
             f"seed {results['seed']}; weights: each method's own (`{context.get('protocol', 'per-method')}`). "
             "AP@0.5, BEV IoU, all scores, whole split. Each cell: with the receiver's defence / without it "
             f"(defence: {results['defence']}).", ""]
    titles = {"pose_noise": "Localisation error (Gaussian sigma of x, y and yaw)",
              "pose_bias": "Localisation bias (constant, world x and yaw)", "delay": "Delay",
              "loss": "Message loss", "attack": "Malicious nearest sender", "mixed_sensors": "Mixed sensors"}
    for sweep, rows in results["sweeps"].items():
        png = plot_sweep(rows, titles.get(sweep, sweep), out / f"robustness_{sweep}.png")
        lines += [f"## {titles.get(sweep, sweep)}", "", *sweep_table(rows), "", f"![{sweep}]({png.name})", ""]
    attack = {r["label"]: r for r in results["sweeps"].get("attack", [])}
    if "spoof" in attack and attack["spoof"]["spoof_success"]:
        lines += ["## Attack success", "", "| method | spoofed cars shown (defence / none) | erased cars hidden "
                  "(defence / none) |", "|---|---|---|"]
        erase = results.get("erase_success", {})
        for m in METHODS:
            s = attack["spoof"]["spoof_success"].get(m, {})
            e = erase.get(m, {})
            lines.append(f"| {m} | {_pct(s.get('defended'))} / {_pct(s.get('undefended'))} % | "
                         f"{_pct(e.get('defended'))} / {_pct(e.get('undefended'))} % |")
        lines += ["", "Spoofed: share of pasted fake cars with a detection of confidence >= 0.5 at BEV IoU >= 0.3. "
                  "Erased: share of the cars found on the clean channel that the attack hid (cars the receiver "
                  "itself hardly sees). PGD and replay show in the AP table above.", ""]
    clean = attack.get("none")
    if clean:
        lines += ["## The defence on an honest channel", "", "| method | senders flagged | TPs lost (conf. 0.5) | "
                  "ms per sender |", "|---|---|---|---|"]
        for m in COOPERATIVE:
            tp_def, tp_raw = clean["tp_defended_undefended"].get(m, (None, None))
            lost = None if not tp_raw else (tp_raw - tp_def) / tp_raw
            lines.append(f"| {m} | {_pct(clean['flagged'].get(m))} % | {_pct(lost)} % | "
                         f"{clean['ms_per_sender'].get(m) or 0:.2f} |")
        lines.append("")
    lines += ["## Targets", "", "| target | met | measured |", "|---|---|---|"]
    lines += [f"| {what} | {'yes' if met else '**no**'} | {numbers} |" for what, met, numbers in targets(results)]
    lines += ["", f"Command: `{context.get('command', 'coff robustness')}`. Every setting's metrics.json is under "
              "the sweep's folder beside this file.", ""]
    path = out / "robustness.md"
    path.write_text("\n".join(lines))
    (out / "robustness.json").write_text(json.dumps(results, indent=1, default=str))
    return path


MIXES = (("vlp16", "vlp16"), ("vlp16", "hdl64"), ("hdl64", "vlp16"), ("hdl64", "hdl64"))


def mixed_sensor_rows(root: Path, seed: int, scenes: int, frames: int, weight_set, cfg: EvalConfig, fusion_cfg,
                      context: dict) -> list[dict]:
    """The clean channel on intersections simulated with each (receiver, sender) LiDAR pair: same scenes."""
    from coff.data.opv2v import OPV2VDataset, read_protocol, write_frame, write_protocol
    from coff.sim.simulate import SimConfig, simulate_scenario

    rows = []
    for receiver, sender in MIXES:
        folder = Path(root) / f"{receiver}_rx_{sender}_tx"
        for k in range(scenes):
            sim = SimConfig(scenario="intersection", lidar=receiver, sender_lidar=sender, n_senders=1 + k % 3,
                            n_frames=frames, seed=seed, index=k, split="test")
            if read_protocol(folder, "test", sim.name).get("config") != sim.settings()["config"]:
                for frame in simulate_scenario(sim):
                    write_frame(folder, "test", frame)
                write_protocol(folder, "test", sim.name, sim.settings())
        dataset = OPV2VDataset(folder, "test")
        n = count_frames(dataset, HISTORY)
        row, _ = _one_setting(dataset, weight_set, Perturbation(), DefenceConfig(), cfg, fusion_cfg,
                              {**context, "data": str(folder)}, n, folder / "eval", progress=True)
        rows.append({"label": f"receiver {receiver}, senders {sender}", **row})
    return rows
