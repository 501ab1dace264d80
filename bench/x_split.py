"""How CoFF's X splits senders between its three branches under each reading of S, on a dataset's maps.

For each weights file (default: the shipped ``coff`` and ``fcooper``) and each frame of the split
(``--frames N``: N frames spread evenly over it), the receiver and its senders (``select_senders``)
are encoded with the alignment the weights were trained with (``--align`` overrides), and every
sender with a non-empty overlap gives S and X under each ``s_mode`` (relative, mean_l2,
per_channel) with the default constants (``FusionConfig()``: `coff calibrate`'s on the simulator) or
those of ``--fusion-config`` (e.g. coff/configs/fusion_paper.yaml, the paper's).
``per_channel`` gives 128 values of S and X per sender: they are pooled, so each sender counts 128
times (the same weight for every sender).

Printed (markdown):

1. per weights and s_mode: S p10/p50/p90, the share of senders in S < t1 / t1 <= S < t2 / S >= t2,
   X p10/p50/p90 and X's spread (p90 - p10);
2. the same split and X per scenario (the scenario name's prefix) and per number of senders;
3. S and X medians against relative heading (|yaw difference|), receiver–sender distance and the
   overlap share A_o/A, with Spearman's rank correlation of S with each;
4. the per-cell X (``x_scope: cell``, an extension, not the paper's CoFF) in windows of
   ``--windows`` cells: its distribution over the overlap cells only the sender sees (the sender's
   vector is non-zero, the receiver's is zero; the encoder's background is exactly 0) and over the
   cells both see, the margin between the two (medians, means, and the AUC: the chance that a
   sender-only cell's value is above a both-see cell's, 0.5 = no separation), and, per sender, how
   often the sender-only cells get the higher mean X.  The AUC of S says how well the window's S
   separates the two kinds whatever the thresholds; the AUC of X, how much of it the paper's
   constants keep.  A second row per window keeps the sender's own A_o/A in X instead of the
   window's (S local only), to show what the window's area term does.

    .venv/bin/python bench/x_split.py --data data/train_v4 --split validate
    .venv/bin/python bench/x_split.py --weights fcooper --align features --frames 20
"""
from __future__ import annotations

import argparse
import dataclasses
import ctypes
import ctypes.util
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from coff.data.opv2v import OPV2VDataset
from coff.eval.records import KINDS, scenario_kind
from coff.fusion.coff import branch_shares, cell_similarity, enhancement_x, similarity
from coff.fusion.config import ALIGNMENTS, S_MODES, FusionConfig
from coff.fusion.pipeline import (points_tensors, receiver_grid_views, select_senders, sender_clouds,
                                  sender_transforms, trained_alignment)
from coff.geometry.transforms import yaw_of
from coff.model.detector import load_detector

HEADING_BINS = (0.0, 15.0, 45.0, 135.0, 180.01)  # |yaw difference|, degrees
DISTANCE_BINS = (0.0, 10.0, 20.0, 30.0, np.inf)  # receiver–sender LiDAR distance in the ground plane, m
OVERLAP_BINS = (0.0, 0.2, 0.3, 0.4, 1.01)  # A_o / A
CELL_KINDS = ("sender_only", "both")


@dataclass
class SenderRecord:
    """One sender of one frame: where it is, and S and X under every s_mode."""

    weights: str
    scenario: str  # multilane | intersection | parking | other
    n_senders: int
    heading_deg: float  # |yaw of T_sender->receiver|, in [0, 180]
    distance_m: float
    overlap_share: float  # A_o / A
    s: dict[str, np.ndarray] = field(default_factory=dict)  # s_mode -> (1,) or (C,)
    x: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class CellSamples:
    """Per-cell S and X of one (weights, s_mode, window, area term) per cell kind, and per-sender means."""

    x: dict[str, list] = field(default_factory=lambda: {k: [] for k in CELL_KINDS})
    s: dict[str, list] = field(default_factory=lambda: {k: [] for k in CELL_KINDS})
    sender_means: list = field(default_factory=list)  # (mean X sender-only, mean X both) per sender with both


def release_freed_memory() -> None:
    """Give freed heap memory back to the OS (glibc's ``malloc_trim``; nothing elsewhere).

    Each sender makes many float64 temporaries of 128 x 109 x 97 cells between the small arrays the
    benchmark keeps, so the freed space stays in the heap: 4.9 GB resident after 30 frames without
    this, 0.4 GB with it.
    """
    name = ctypes.util.find_library("c")
    libc = ctypes.CDLL(name) if name else None
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


def frame_indices(count: int, wanted: int) -> list[int]:
    """``wanted`` frames spread evenly over ``count`` (all of them for 0 or more than there are)."""
    if wanted <= 0 or wanted >= count:
        return list(range(count))
    return sorted(set(np.linspace(0, count - 1, wanted).round().astype(int).tolist()))


@torch.no_grad()
def measure(weights: str, dataset: OPV2VDataset, indices: list[int], align: str | None,
            windows: list[int], base: FusionConfig) -> tuple[list[SenderRecord], dict, str]:
    """Sender records and per-cell samples {(s_mode, window, area): CellSamples} of one weights file."""
    detector = load_detector(weights).eval()
    align = align or trained_alignment(weights)
    cfg = dataclasses.replace(base, align=align)
    grid = detector.cfg.grid
    records, cells = [], {}
    for index in indices:
        frame = dataset[index]
        senders = select_senders(frame, cfg)
        if not senders:
            continue
        transforms = sender_transforms(frame.receiver, senders)
        clouds = [frame.receiver.points] + sender_clouds(senders, transforms, grid, cfg)
        maps = detector.encode_batch(points_tensors(clouds, "cpu"))  # (1 + K, C, H, W)
        receiver = maps[0]
        warped, masks = receiver_grid_views(maps[1:], transforms, grid, cfg)
        receiver_seen = receiver.abs().sum(dim=0) > 0  # (H, W)
        for sender_map, mask, T in zip(warped, masks, transforms):
            overlap = int(mask.sum())
            if overlap == 0:
                continue
            share = overlap / mask.numel()
            record = SenderRecord(weights, scenario_kind(frame.scenario), len(senders),
                                  abs(float(np.degrees(yaw_of(T)))), float(np.hypot(T[0, 3], T[1, 3])), share)
            for mode in S_MODES:
                s = similarity(receiver, sender_map, mask, mode)
                record.s[mode] = s.double().numpy()
                record.x[mode] = enhancement_x(s.double(), share, cfg).numpy()
            records.append(record)
            sender_seen = sender_map.abs().sum(dim=0) > 0
            kinds = {"sender_only": mask & sender_seen & ~receiver_seen, "both": mask & sender_seen & receiver_seen}
            for mode in S_MODES:
                for window in windows:
                    s_cells, window_share = cell_similarity(receiver, sender_map, mask, mode, window)
                    s_mean = s_cells.mean(dim=0)  # (H, W); channel mean
                    for area, shares in (("window", window_share), ("sender", share)):
                        x_cells = enhancement_x(s_cells, shares, cfg).mean(dim=0)  # (H, W); channel mean
                        sample = cells.setdefault((mode, window, area), CellSamples())
                        for kind, where in kinds.items():
                            sample.x[kind].append(x_cells[where].numpy())
                            sample.s[kind].append(s_mean[where].numpy())
                        if kinds["sender_only"].any() and kinds["both"].any():
                            sample.sender_means.append((float(x_cells[kinds["sender_only"]].mean()),
                                                        float(x_cells[kinds["both"]].mean())))
        release_freed_memory()
    return records, cells, align


def pooled(records: list[SenderRecord], what: str, mode: str) -> np.ndarray:
    """Every value of S or X under ``mode`` (per_channel: 128 per sender)."""
    if not records:
        return np.zeros(0)
    return np.concatenate([getattr(r, what)[mode] for r in records])


def pct(values: np.ndarray, q: float, digits: int = 3) -> str:
    return "—" if len(values) == 0 else f"{np.percentile(values, q):.{digits}f}"


def s_digits(mode: str) -> int:
    return 4 if mode == "per_channel" else 3


def branches(s: np.ndarray, cfg: FusionConfig) -> list[str]:
    if len(s) == 0:
        return ["—"] * 3
    return [f"{100 * share:.0f}" for share in branch_shares(s, cfg)]


def table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def ranks(values) -> np.ndarray:
    """0-based ranks, ties given their mean rank."""
    values = np.asarray(values, float)
    order = np.argsort(values, kind="stable")
    _, first, counts = np.unique(values[order], return_index=True, return_counts=True)
    out = np.empty(len(values))
    out[order] = np.repeat(first + (counts - 1) / 2, counts)
    return out


def spearman(a, b) -> float:
    """Spearman's rank correlation."""
    if len(a) < 3:
        return float("nan")
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def auc(higher: np.ndarray, lower: np.ndarray) -> float:
    """P(a value of ``higher`` > one of ``lower``), ties counted half (Mann–Whitney U / (n_h n_l))."""
    if len(higher) == 0 or len(lower) == 0:
        return float("nan")
    r = ranks(np.concatenate([higher, lower]))[:len(higher)]
    return float((r.sum() - len(higher) * (len(higher) - 1) / 2) / (len(higher) * len(lower)))


def overall_table(runs: dict, cfg: FusionConfig) -> str:
    rows = []
    for weights, (records, _, align) in runs.items():
        for mode in S_MODES:
            s, x = pooled(records, "s", mode), pooled(records, "x", mode)
            d = s_digits(mode)
            spread = "—" if len(x) == 0 else f"{np.percentile(x, 90) - np.percentile(x, 10):.3f}"
            rows.append([f"`{weights}` ({align})", mode, len(records), pct(s, 10, d), pct(s, 50, d), pct(s, 90, d),
                         *branches(s, cfg), pct(x, 10), pct(x, 50), pct(x, 90), spread])
    return table(["weights (align)", "s_mode", "senders", "S p10", "S p50", "S p90", "S<t1 %", "t1≤S<t2 %",
                  "S≥t2 %", "X p10", "X p50", "X p90", "X p90−p10"], rows)


def group_table(runs: dict, cfg: FusionConfig, title: str, key, groups) -> str:
    rows = []
    for weights, (records, _, _) in runs.items():
        for group in groups:
            chosen = [r for r in records if key(r) == group]
            if not chosen:
                continue
            for mode in S_MODES:
                s, x = pooled(chosen, "s", mode), pooled(chosen, "x", mode)
                rows.append([f"`{weights}`", group, mode, len(chosen), *branches(s, cfg),
                             pct(x, 10), pct(x, 50), pct(x, 90)])
    return table(["weights", title, "s_mode", "senders", "S<t1 %", "t1≤S<t2 %", "S≥t2 %", "X p10", "X p50",
                  "X p90"], rows)


def binned_table(runs: dict, title: str, attribute: str, edges, unit: str) -> str:
    rows = []
    for weights, (records, _, _) in runs.items():
        values = np.array([getattr(r, attribute) for r in records])
        for lo, hi in zip(edges[:-1], edges[1:]):
            chosen = [r for r, v in zip(records, values) if lo <= v < hi]
            label = f"[{lo:g}, {hi:g})" if np.isfinite(hi) and hi < edges[-1] else f"≥ {lo:g}"
            cols = []
            for mode in S_MODES:
                cols += [pct(pooled(chosen, "s", mode), 50, s_digits(mode)), pct(pooled(chosen, "x", mode), 50)]
            rows.append([f"`{weights}`", label + unit, len(chosen), *cols])
        rho = [f"{spearman(values, [float(r.s[mode].mean()) for r in records]):+.2f}" for mode in S_MODES]
        rows.append([f"`{weights}`", "Spearman ρ(value, S)", len(records), rho[0], "", rho[1], "", rho[2], ""])
    header = ["weights", title, "senders"]
    for mode in S_MODES:
        header += [f"S p50 {mode}", f"X p50 {mode}"]
    return table(header, rows)


def cell_table(runs: dict) -> str:
    rows = []
    for weights, (_, cells, _) in runs.items():
        for (mode, window, area), sample in sorted(cells.items(), key=lambda kv: (S_MODES.index(kv[0][0]),
                                                                                   kv[0][1], kv[0][2] != "window")):
            alone, both = (np.concatenate(sample.x[k]) if sample.x[k] else np.zeros(0) for k in CELL_KINDS)
            s_alone, s_both = (np.concatenate(sample.s[k]) if sample.s[k] else np.zeros(0) for k in CELL_KINDS)
            means = np.array(sample.sender_means).reshape(-1, 2)
            margin = "—" if not len(alone) or not len(both) else f"{np.median(alone) - np.median(both):+.3f}"
            mean_margin = "—" if not len(alone) or not len(both) else f"{alone.mean() - both.mean():+.3f}"
            higher = "—" if not len(means) else f"{100 * np.mean(means[:, 0] > means[:, 1]):.0f} % of {len(means)}"
            d = s_digits(mode)
            rows.append([f"`{weights}`", mode, window, area, len(alone), pct(s_alone, 50, d), pct(alone, 10),
                         pct(alone, 50), pct(alone, 90), len(both), pct(s_both, 50, d), pct(both, 10),
                         pct(both, 50), pct(both, 90), f"{auc(s_alone, s_both):.2f}", margin, mean_margin,
                         f"{auc(alone, both):.2f}", higher])
    return table(["weights", "s_mode", "window", "A_o/A of", "sender-only cells", "S p50", "X p10", "X p50",
                  "X p90", "both-see cells", "S p50", "X p10", "X p50", "X p90", "AUC S", "X margin p50",
                  "X margin mean", "AUC X", "senders: sender-only mean X higher"], rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", nargs="+", default=["coff", "fcooper"], help="shipped names or checkpoints")
    parser.add_argument("--data", default="data/train_v4", help="OPV2V-layout dataset root")
    parser.add_argument("--split", default="validate")
    parser.add_argument("--frames", type=int, default=0, help="frames spread over the split (0: all)")
    parser.add_argument("--align", choices=ALIGNMENTS, default=None,
                        help="sender alignment (default: the one each weights file was trained with)")
    parser.add_argument("--windows", type=int, nargs="+", default=[3, 9, 25],
                        help="per-cell X windows, odd numbers of map cells")
    parser.add_argument("--fusion-config", default=None, help="FusionConfig YAML (default: FusionConfig())")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    for window in args.windows:
        FusionConfig(x_scope="cell", x_window=window)  # the same check (and message) as the config's
    torch.set_num_threads(args.threads)
    dataset = OPV2VDataset(args.data, args.split)
    indices = frame_indices(len(dataset), args.frames)
    started = time.perf_counter()
    cfg = FusionConfig.from_yaml(args.fusion_config) if args.fusion_config else FusionConfig()
    runs = {w: measure(w, dataset, indices, args.align, args.windows, cfg) for w in args.weights}
    print(f"{len(indices)} frames of {args.data} ({args.split}), {args.threads} torch thread(s), "
          f"{time.perf_counter() - started:.0f} s; thresholds t1 = {cfg.t1}, t2 = {cfg.t2}, "
          f"c1 = {cfg.c1}, c2 = {cfg.c2}, x_max = {cfg.x_max}\n")
    print("### S and X per s_mode\n")
    print(overall_table(runs, cfg) + "\n")
    print("### By scenario\n")
    print(group_table(runs, cfg, "scenario", lambda r: r.scenario, KINDS + ("other",)) + "\n")
    print("### By number of senders in the frame\n")
    print(group_table(runs, cfg, "senders in frame", lambda r: r.n_senders, (1, 2, 3)) + "\n")
    print("### By relative heading |Δyaw|\n")
    print(binned_table(runs, "Δyaw (abs)", "heading_deg", HEADING_BINS, "°") + "\n")
    print("### By receiver–sender distance\n")
    print(binned_table(runs, "distance", "distance_m", DISTANCE_BINS, " m") + "\n")
    print("### By overlap share A_o/A\n")
    print(binned_table(runs, "A_o/A", "overlap_share", OVERLAP_BINS, "") + "\n")
    print("### Per-cell X (x_scope: cell, an extension): cells only the sender sees vs cells both see\n")
    print(cell_table(runs))


if __name__ == "__main__":
    main()
