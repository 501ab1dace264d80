"""Figures of docs/simulator.md: what each realism feature does to a simulated HDL-64 scan.

    .venv/bin/python bench/realism_figures.py               # writes bench_results/sim_*.png
    .venv/bin/python bench/realism_figures.py --write-docs  # writes docs/img/sim_*.png (tracked files)
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from coff.sim.materials import MATERIALS
from coff.sim.mesh import GROUND, PERSON, STATIC
from coff.sim.simulate import SimConfig, prepare, render_frame

ROOT = Path(__file__).resolve().parents[1]
GROUPS = {  # material name -> legend group
    "vehicle paint": ("paint_black", "paint_grey", "paint_white"), "glass": ("glass",),
    "tyres, trim, lamps, plates": ("tyre", "rim", "plastic", "lamp", "plate", "interior"),
    "vegetation": ("foliage", "bark"), "buildings, walls": ("facade", "window", "concrete"),
    "street furniture": ("metal", "wire_mesh", "pole", "sign"), "people": ("clothing", "skin"),
    "road, paint, grass": ("asphalt", "lane_paint", "grass"),
}
COLOURS = ("tab:red", "tab:cyan", "black", "tab:green", "tab:brown", "tab:purple", "tab:orange", "0.75")


def material_group(surface: np.ndarray) -> np.ndarray:
    names = np.array([m.name for m in MATERIALS])[surface]
    group = np.full(len(surface), len(GROUPS) - 1)
    for k, members in enumerate(GROUPS.values()):
        group[np.isin(names, members)] = k
    return group


def scan_of(world: str, seed: int = 4, scenario: str = "multilane"):
    cfg = SimConfig(scenario=scenario, lidar="hdl64", n_senders=1, n_frames=1, seed=seed, split="test", world=world)
    frame, scans = render_frame(prepare(cfg), 0)
    return frame, scans[0]


def bev(ax, points, surface, title, extent=35.0):
    group = material_group(surface)
    for k, (name, colour) in enumerate(zip(GROUPS, COLOURS)):
        sel = (group == k) & (np.abs(points[:, 0]) < extent) & (np.abs(points[:, 1]) < extent)
        ax.scatter(points[sel, 0], points[sel, 1], s=0.15 if k == len(GROUPS) - 1 else 0.5, c=colour, label=name,
                   rasterized=True)
    ax.set_aspect("equal")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (m)")


def side_of_object(ax, points, surface, owner, which, title):
    sel = owner == which
    p, g = points[sel], material_group(surface[sel])
    along = p[:, 0] * np.cos(np.arctan2(p[:, 1].mean(), p[:, 0].mean()) + np.pi / 2) + \
        p[:, 1] * np.sin(np.arctan2(p[:, 1].mean(), p[:, 0].mean()) + np.pi / 2)
    for k, (name, colour) in enumerate(zip(GROUPS, COLOURS)):
        m = g == k
        if m.any():
            ax.scatter(along[m], p[m, 2], s=3, c=colour, label=name)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("across the line of sight (m)")
    ax.set_ylabel("z, sensor frame (m)")


def main() -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    out = ROOT / "docs" / "img" if args.write_docs else Path("bench_results")
    out.mkdir(parents=True, exist_ok=True)

    real, real_scan = scan_of("realistic")
    clean, clean_scan = scan_of("clean")
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.4))
    bev(axes[0], clean.receiver.points, clean_scan.surface, "clean world (coff's first simulator)")
    bev(axes[1], real.receiver.points, real_scan.surface, "realistic world (this simulator), same layout")
    axes[1].legend(loc="upper right", markerscale=12, fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "sim_clean_vs_realistic.png", dpi=110)

    pts, own, surf = real.receiver.points, real_scan.owner, real_scan.surface
    dist = np.hypot(pts[:, 0], pts[:, 1])
    cars = [o for o in np.unique(own[own >= 0]) if (own == o).sum() > 150 and dist[own == o].mean() < 15]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    if cars:
        side_of_object(axes[0], pts, surf, own, cars[0], "a car at < 15 m: glass gaps, wheels, plates, mixed pixels")
        axes[0].legend(fontsize=6, markerscale=3)
    veg = (material_group(surf) == 3) & (own == STATIC)
    axes[1].scatter(dist[veg], pts[veg, 2], s=0.4, c="tab:green", rasterized=True)
    axes[1].set_title("vegetation: returns scattered through canopies and hedges", fontsize=10)
    axes[1].set_xlabel("range (m)")
    axes[1].set_ylabel("z (m)")
    ground = own == GROUND
    edges = np.arange(0, 62, 4)
    for world, frame, scan, colour in (("clean", clean, clean_scan, "0.5"), ("realistic", real, real_scan, "tab:blue")):
        d = np.hypot(frame.receiver.points[:, 0], frame.receiver.points[:, 1])[scan.owner == GROUND]
        axes[2].plot(edges[:-1] + 2, np.histogram(d, edges)[0], "o-", color=colour, label=world)
    axes[2].set_yscale("log")
    axes[2].set_title("ground returns per 4 m ring: loss with range and incidence", fontsize=10)
    axes[2].set_xlabel("range (m)")
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(out / "sim_realism_details.png", dpi=110)
    people = int((own == PERSON).sum())
    print(f"realistic: {len(pts)} points ({people} on people, {int(ground.sum())} ground); clean: "
          f"{len(clean.receiver.points)} points; wrote {out}/sim_clean_vs_realistic.png, sim_realism_details.png")


if __name__ == "__main__":
    main()
