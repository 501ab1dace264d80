"""The report's figures (matplotlib, Agg): CDFs, PR and by-distance curves, BEV panels, heatmaps.

Every function takes plain arrays and a path, writes one PNG and returns the path, so the
experiment code decides *what* to draw and this module only decides *how*.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import PowerNorm  # noqa: E402
from matplotlib.ticker import MaxNLocator, NullFormatter  # noqa: E402

from coff.data.render import draw_agents, draw_boxes, draw_points, draw_range_ring  # noqa: E402
from coff.geometry.grid import BEVGrid  # noqa: E402

# One colour per method everywhere in the report, so figures can be compared at a glance.
METHOD_COLOURS = {
    "ego": "tab:gray", "late": "tab:olive", "early": "tab:purple", "fcooper": "tab:blue",
    "coff_noenh": "tab:cyan", "coff": "tab:red", "coff_trained": "tab:orange",
}
DPI = 110
OVERLAP_COLOUR = "magenta"
RECEIVER_POINTS = "0.45"  # grey: the receiver's own cloud; senders use coff.data.render's agent colours


def _colour(label: str, i: int) -> str:
    return METHOD_COLOURS.get(label, f"C{i % 10}")


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Figures with a layout engine (constrained) are already tight; the rest get cropped here.
    fig.savefig(path, dpi=DPI, bbox_inches=None if fig.get_layout_engine() is not None else "tight")
    plt.close(fig)
    return path


def _empty_note(ax, text: str = "no data") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="gray")


def plot_cdfs(panels: dict[str, dict[str, np.ndarray]], xlabel: str, path: Path, title: str = "") -> Path:
    """Empirical CDFs: one subplot per panel name, one step curve per series label."""
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.0), squeeze=False, layout="constrained")
    for ax, (panel_name, series) in zip(axes[0], panels.items()):
        drawn = False
        for i, (label, values) in enumerate(series.items()):
            values = np.sort(np.asarray(values, dtype=float)[np.isfinite(values)])
            if len(values) == 0:
                continue
            cdf = np.arange(1, len(values) + 1) / len(values)
            ax.step(np.concatenate([[values[0]], values]), np.concatenate([[0.0], cdf]),
                    where="post", label=f"{label} (n={len(values)})", color=_colour(label, i), lw=1.8)
            drawn = True
        if not drawn:
            _empty_note(ax)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("CDF (fraction of cases)")
        ax.set_ylim(0, 1.02)
        ax.set_title(panel_name)
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(loc="lower right", fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_pr_curves(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path,
                   marks: dict[str, Sequence[tuple[float, float, str]]] | None = None,
                   title: str = "Precision-recall (IoU 0.5)") -> Path:
    """PR curves ``label -> (precision, recall)``; ``marks`` adds (recall, precision, text) dots."""
    fig, ax = plt.subplots(figsize=(6.0, 4.8))
    for i, (label, (precision, recall)) in enumerate(curves.items()):
        if len(recall) == 0:
            continue
        ax.plot(recall, precision, label=label, color=_colour(label, i), lw=1.6)
        for r, p, text in (marks or {}).get(label, ()):
            ax.plot([r], [p], "o", color=_colour(label, i), ms=5)
            ax.annotate(text, (r, p), textcoords="offset points", xytext=(4, 4), fontsize=7)
    if not curves:
        _empty_note(ax)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.0)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def plot_curves(series: dict[str, tuple[np.ndarray, np.ndarray]], xlabel: str, ylabel: str, path: Path,
                title: str = "", ylim: tuple[float, float] | None = (0.0, 1.02), marker: str = "o",
                integer_x: bool = False) -> Path:
    """Line plot of ``label -> (x, y)`` (by-distance recall, sensitivity sweeps)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for i, (label, (x, y)) in enumerate(series.items()):
        # "coff far" and "coff near" share coff's colour; far curves are dashed
        method = label.split()[0]
        colour = _colour(method, i) if method in METHOD_COLOURS else f"C{i % 10}"
        ax.plot(x, y, marker=marker, ms=4, label=label, color=colour, lw=1.6,
                ls="--" if label.endswith("far") else "-")
    if integer_x:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if not series:
        _empty_note(ax)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_histograms(series: dict[str, np.ndarray], xlabel: str, path: Path, title: str = "",
                    vlines: dict[str, float] | None = None, log_x: bool = False) -> Path:
    """Histograms side by side (e.g. the distribution of S under both readings) with threshold lines."""
    fig, axes = plt.subplots(1, max(len(series), 1), figsize=(5.2 * max(len(series), 1), 3.8), squeeze=False,
                             layout="constrained")
    for ax, (label, values) in zip(axes[0], series.items()):
        values = np.asarray(values, dtype=float)
        values = values[np.isfinite(values)]
        if log_x:
            values = values[values > 0]
        if len(values) == 0:
            _empty_note(ax)
        else:
            bins = np.geomspace(values.min(), values.max() * 1.0001 + 1e-12, 40) if log_x else 40
            ax.hist(values, bins=bins, color="tab:blue", alpha=0.8)
            if log_x:
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels overlap on short ranges
        for name, x in (vlines or {}).items():
            ax.axvline(x, color="tab:red", ls="--", lw=1.2)
            ax.annotate(name, (x, 1), xycoords=("data", "axes fraction"), xytext=(3, -12),
                        textcoords="offset points", fontsize=8, color="tab:red")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("count")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


@dataclass
class BEVPanel:
    """One bird's-eye-view panel: clouds, ground truth and predictions, all in the receiver frame."""

    title: str
    clouds: list[tuple[np.ndarray, str, str]] = field(default_factory=list)  # (points (N,>=2), label, colour)
    gt_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    pred_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    agents: list[tuple[np.ndarray, str, str]] = field(default_factory=list)  # (4x4 pose, receiver frame; label; colour)
    overlap: np.ndarray | None = None  # (H, W) bool, outlined when given


def _outline(ax, mask: np.ndarray, grid: BEVGrid, colour: str) -> None:
    """Contour of a (H, W) bool mask on the metric grid (nothing when it is empty or everything)."""
    xs, ys = grid.cell_centers()
    if mask is not None and mask.any() and not mask.all():
        ax.contour(xs, ys, mask.astype(float), levels=[0.5], colors=colour, linewidths=1.4)


def plot_bev_panels(panels: Sequence[BEVPanel], grid: BEVGrid, path: Path, title: str = "") -> Path:
    """Side-by-side BEV panels (receiver / sender / F-Cooper / CoFF ...), GT green, predictions red."""
    n = len(panels)
    aspect = (grid.y_range[1] - grid.y_range[0]) / (grid.x_range[1] - grid.x_range[0])
    fig, axes = plt.subplots(1, n, figsize=(4.4 * n, 4.4 * aspect + 1.0), squeeze=False, layout="constrained")
    for ax, panel in zip(axes[0], panels):
        for points, label, colour in panel.clouds:
            if len(points):
                draw_points(ax, points[grid.contains(points)], colour, label, size=0.25)
        if panel.overlap is not None:
            _outline(ax, panel.overlap, grid, colour=OVERLAP_COLOUR)
            ax.plot([], [], color=OVERLAP_COLOUR, lw=1.4, label="overlap with senders")
        draw_boxes(ax, np.asarray(panel.gt_boxes).reshape(-1, 7), edgecolour="tab:green", linewidth=1.6,
                   label="ground truth")
        draw_boxes(ax, np.asarray(panel.pred_boxes).reshape(-1, 7), edgecolour="tab:red", linewidth=1.0,
                   label="prediction (score >= 0.5)")
        if panel.agents:
            draw_agents(ax, [p for p, _, _ in panel.agents], [c for _, _, c in panel.agents],
                        [label for _, label, _ in panel.agents], arrow_length=4.0)
        draw_range_ring(ax)
        ax.set_xlim(*grid.x_range)
        ax.set_ylim(*grid.y_range)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, receiver frame)")
        ax.set_ylabel("y (m)")
        ax.set_title(panel.title, fontsize=10)
    handles = {}
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    if handles:
        fig.legend(list(handles.values()), list(handles.keys()), loc="outside lower center",
                   ncol=min(len(handles), 7), fontsize=9, frameon=False)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_heatmaps(maps: dict[str, np.ndarray], grid: BEVGrid, path: Path, overlap: np.ndarray | None = None,
                  title: str = "", shared_scale: bool = True) -> Path:
    """Channel-reduced feature maps (H, W) as heatmaps on the receiver grid, overlap outlined."""
    n = len(maps)
    aspect = (grid.y_range[1] - grid.y_range[0]) / (grid.x_range[1] - grid.x_range[0])
    fig, axes = plt.subplots(1, n, figsize=(4.4 * n, 4.4 * aspect * 0.9 + 0.6), squeeze=False, layout="constrained")
    vmax = max((float(np.max(m)) for m in maps.values() if np.size(m)), default=1.0) or 1.0
    extent = (*grid.x_range, *grid.y_range)
    for ax, (name, image) in zip(axes[0], maps.items()):
        # A square-root colour scale keeps the weak (far, occluded) features visible next to Y-enhanced ones.
        norm = PowerNorm(0.5, vmin=0.0, vmax=vmax if shared_scale else max(float(np.max(image)), 1e-9))
        im = ax.imshow(image, origin="lower", extent=extent, cmap="magma", norm=norm, interpolation="nearest")
        if overlap is not None:
            _outline(ax, overlap, grid, colour="cyan")
        ax.set_xlabel("x (m, receiver frame)")
        ax.set_ylabel("y (m)")
        ax.set_title(name, fontsize=10)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, label="feature magnitude (sqrt scale)")
    if title:
        fig.suptitle(title + ("  (cyan: overlap region)" if overlap is not None else ""))
    return _save(fig, path)


def plot_bars(groups: dict[str, dict[str, float]], ylabel: str, path: Path, title: str = "",
              log_y: bool = False, hline: tuple[float, str] | None = None) -> Path:
    """Grouped bars: ``group -> {series: value}`` (thresholds 0.3 vs 0.5, bandwidth per method)."""
    group_names = list(groups)
    series = list(dict.fromkeys(s for g in groups.values() for s in g))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(group_names) * max(len(series), 1) * 0.5 + 3), 4.2))
    width = 0.8 / max(len(series), 1)
    for i, name in enumerate(series):
        values = [groups[g].get(name, np.nan) for g in group_names]
        # one series: colour each bar by its group (a method); several: by series
        colours = [_colour(g, k) if g in METHOD_COLOURS else "0.55" for k, g in enumerate(group_names)] \
            if len(series) == 1 else _colour(name, i)
        ax.bar(np.arange(len(group_names)) + (i - (len(series) - 1) / 2) * width, values, width,
               label=name if len(series) > 1 else None, color=colours)
    ax.set_xticks(np.arange(len(group_names)))
    long_labels = sum(len(g) for g in group_names) > 60
    ax.set_xticklabels(group_names, rotation=30 if long_labels else 0, ha="right" if long_labels else "center")
    ax.set_ylabel(ylabel)
    if log_y:
        ax.set_yscale("log")
    if hline is not None:
        ax.axhline(hline[0], color="k", ls="--", lw=1)
        ax.annotate(hline[1], (0, hline[0]), xycoords=("axes fraction", "data"), xytext=(3, 3),
                    textcoords="offset points", fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(title)
    if len(series) > 1:
        ax.legend(fontsize=8)
    return _save(fig, path)
