"""Simulator benchmark: frame time, peak memory, the paper's motivation statistic, points vs range.

    .venv/bin/python bench/sim.py                # prints the tables; writes the plot to bench_results/
    .venv/bin/python bench/sim.py --write-docs   # also replaces docs/img/points_vs_range.png and the
                                                  # results block of docs/simulator.md (tracked files)
"""
from __future__ import annotations

import argparse
import platform
import resource
import time
from pathlib import Path

import numpy as np

from coff.geometry.grid import BEVGrid
from coff.sim.actors import make_vehicle, vehicles_mesh
from coff.sim.raycast import RayGrid, World, cast_scan
from coff.sim.scenes import SCENARIOS
from coff.sim.simulate import SimConfig, prepare, render_frame, sensor_pose
from coff.sim.world import ground_z

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "simulator.md"
PLOT = ROOT / "docs" / "img" / "points_vs_range.png"
RANGE_BINS = np.arange(0, 101, 10)


def time_frames(lidar: str, n_scenes: int, n_frames: int) -> list[float]:
    """Seconds per 2-agent frame (receiver + 1 sender), layout building included, over all scenarios."""
    times = []
    for kind in SCENARIOS:
        for seed in range(n_scenes):
            cfg = SimConfig(scenario=kind, lidar=lidar, n_senders=1, n_frames=n_frames, seed=seed)
            start = time.perf_counter()
            sim = prepare(cfg)
            build = time.perf_counter() - start
            for f in range(n_frames):
                start = time.perf_counter()
                render_frame(sim, f)
                times.append(time.perf_counter() - start + build / n_frames)
    return times


def motivation(kind: str, n_senders: int, n_scenes: int, n_frames: int) -> dict:
    """Share of in-range GT vehicles the receiver barely sees (<5 points) but a sender sees (>=5)."""
    grid = BEVGrid()  # receiver range x in [-70.4, 70.4], y in [-40, 40]
    total = hidden_seen = seen_any = occluded = 0
    for seed in range(n_scenes):
        cfg = SimConfig(scenario=kind, lidar="vlp16", n_senders=n_senders, n_frames=n_frames, seed=seed,
                        split="test")
        sim = prepare(cfg)
        for f in range(n_frames):
            frame = render_frame(sim, f)[0]
            in_range = grid.contains(frame.gt_in_receiver_frame())
            own = frame.gt.visibility[frame.receiver.cav_id][in_range]
            other = np.max([frame.gt.visibility[s.cav_id][in_range] for s in frame.senders], axis=0)
            candidates = (own < 5) & (other >= 5)
            total += int(in_range.sum())
            hidden_seen += int(candidates.sum())
            seen_any += int(((own >= 5) | (other >= 5)).sum())
            occluded += _occluded_count(sim, frame, np.flatnonzero(in_range)[candidates], f / 10.0)
    return {"kind": kind, "senders": n_senders, "gt": total, "share": hidden_seen / max(total, 1),
            "share_of_seen": hidden_seen / max(seen_any, 1), "occluded": occluded / max(total, 1)}


def _occluded_count(sim, frame, gt_index: np.ndarray, t: float) -> int:
    """How many of these GT vehicles would get >= 5 receiver points with nothing in the way."""
    by_id = {v.vid: v for v in sim.scene.vehicles}
    count = 0
    for i in gt_index:
        car = by_id[int(frame.gt.ids[i])]
        alone = World(static=vehicles_mesh([car], t, ground_z(sim.terrain, [car], t)))
        scan = cast_scan(sim.grid, alone, frame.receiver.pose, np.random.default_rng(0), noise=False)
        count += int(len(scan.points) - (scan.owner < 0).sum() >= 5)
    return count


def points_vs_range(lidar: str, n_scenes: int) -> dict:
    """Per 10 m bin of distance from the agent: mean / median points on vehicles with >= 1 point."""
    dists, counts = [], []
    for kind in SCENARIOS:
        for seed in range(n_scenes):
            cfg = SimConfig(scenario=kind, lidar=lidar, n_senders=1, n_frames=1, seed=seed, split="test")
            frame = render_frame(prepare(cfg), 0)[0]
            for agent in frame.agents:
                d = np.hypot(*(frame.gt.boxes[:, :2] - agent.pose[:2, 3]).T)
                n = frame.gt.visibility[agent.cav_id]
                keep = (n > 0) & (frame.gt.ids != agent.cav_id)
                dists.append(d[keep])
                counts.append(n[keep])
    d, n = np.concatenate(dists), np.concatenate(counts)
    which = np.digitize(d, RANGE_BINS) - 1
    rows = []
    for b in range(len(RANGE_BINS) - 1):
        sel = n[which == b]
        rows.append((len(sel), float(sel.mean()) if len(sel) else 0.0, float(np.median(sel)) if len(sel) else 0.0))
    return {"lidar": lidar, "rows": rows}


def isolated_car(lidar: str) -> list[int]:
    """Noise-free points on one unoccluded car seen from behind at each bin centre (no dropout)."""
    cfg = SimConfig(lidar=lidar, dropout=0.0, range_noise=0.0)
    grid = RayGrid(cfg.lidar_model)
    rng = np.random.default_rng(0)
    out = []
    for centre in RANGE_BINS[:-1] + 5:
        car = make_vehicle(rng, 1, "car", float(centre), 0.0, 0.0, length=4.6)
        car.dims = np.array([4.6, 1.8, 1.5])  # a fixed 4.6 x 1.8 x 1.5 m car (its shape is still random)
        car.body = "sedan"
        scan = cast_scan(grid, World(static=vehicles_mesh([car], 0.0)),
                         sensor_pose(0, 0, 0, cfg.lidar_model.mount_height), rng, noise=False)
        out.append(int((scan.owner == 1).sum()))
    return out


def plot(curves: list[dict], isolated: dict[str, list[int]], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    centres = RANGE_BINS[:-1] + 5
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for c, colour in zip(curves, ("tab:blue", "tab:red")):
        ax.plot(centres, [r[1] for r in c["rows"]], "o-", color=colour, label=f"{c['lidar']} mean, in scenes")
        ax.plot(centres, [max(v, 0.5) for v in isolated[c["lidar"]]], "--", color=colour,
                label=f"{c['lidar']} one unoccluded car")
    ax.set_yscale("log")
    ax.set_xlabel("distance from the agent (m)")
    ax.set_ylabel("points on a vehicle (vehicles with >= 1 point)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _motivation_lines(n_scenes: int) -> list[str]:
    lines = ["", "Motivation statistic (vlp16, split=test seeds 0..N-1, 3 frames each): share of GT vehicles in the "
             "receiver's range (x in [0, 70.4], y in [-40, 40]) with < 5 receiver points but >= 5 points "
             "from some sender; target >= 15 %. 'occlusion only' counts just those the receiver would see "
             "with >= 5 points if nothing stood in the way (the rest are hidden by range sparsity alone).", "",
             "| scenario | senders | GT vehicles in range | share of all in range | of those seen by anyone | "
             "occlusion only |", "|---|---|---|---|---|---|"]
    for kind in ("intersection", "parking", "multilane"):
        for senders in (1, 2, 3):
            m = motivation(kind, senders, n_scenes, 3)
            lines.append(f"| {kind} | {senders} | {m['gt']} | {100 * m['share']:.1f} % | "
                         f"{100 * m['share_of_seen']:.1f} % | {100 * m['occluded']:.1f} % |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4, help="scenes per scenario kind for timing")
    parser.add_argument("--stat-scenes", type=int, default=15,
                        help="scenes per kind for the motivation statistic (0: leave it out, e.g. to time alone)")
    parser.add_argument("--write-docs", action="store_true",
                        help="replace the results block of docs/simulator.md and its plot (tracked files)")
    parser.add_argument("--out", type=Path, default=Path("bench_results"),
                        help="where the plot goes without --write-docs (default: bench_results/)")
    args = parser.parse_args()

    lines = [f"Machine: {platform.processor() or platform.machine()}, {__import__('os').cpu_count()} CPU cores, "
             f"numpy {np.__version__}; default thread settings.", "",
             "| LiDAR | rays per agent | s / 2-agent frame (mean) | median | max | target |",
             "|---|---|---|---|---|---|"]
    for lidar, target in (("vlp16", 0.5), ("hdl64", 3.0)):
        t = np.array(time_frames(lidar, args.scenes, 3))
        model = SimConfig(lidar=lidar).lidar_model
        lines.append(f"| {lidar} | {model.n_beams} x {model.n_azimuth} | {t.mean():.3f} | {np.median(t):.3f} | "
                     f"{t.max():.3f} | <= {target} |")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    lines += ["", f"Peak memory (ru_maxrss of the whole benchmark process): {peak_mb:.0f} MB (target <= 2048 MB)."]
    if args.stat_scenes > 0:
        lines += _motivation_lines(args.stat_scenes)
    curves = [points_vs_range(lidar, args.scenes) for lidar in ("vlp16", "hdl64")]
    isolated = {lidar: isolated_car(lidar) for lidar in ("vlp16", "hdl64")}
    lines += ["", "Points per vehicle vs distance from the agent (vehicles with >= 1 point; all three scenarios; "
              "'alone' = one unoccluded 4.6 x 1.8 x 1.5 m car seen from behind, no noise):", "",
              "| range (m) | vlp16 cars | vlp16 mean | vlp16 median | vlp16 alone | hdl64 cars | hdl64 mean | "
              "hdl64 median | hdl64 alone |", "|---|---|---|---|---|---|---|---|---|"]
    for b in range(len(RANGE_BINS) - 1):
        v, h = curves[0]["rows"][b], curves[1]["rows"][b]
        lines.append(f"| {RANGE_BINS[b]}-{RANGE_BINS[b + 1]} | {v[0]} | {v[1]:.0f} | {v[2]:.0f} | "
                     f"{isolated['vlp16'][b]} | {h[0]} | {h[1]:.0f} | {h[2]:.0f} | {isolated['hdl64'][b]} |")
    report = "\n".join(lines)
    print(report)
    if args.write_docs:
        plot(curves, isolated, PLOT)
        _write_results(report)
    else:
        args.out.mkdir(parents=True, exist_ok=True)
        plot(curves, isolated, args.out / PLOT.name)
        print(f"wrote {args.out / PLOT.name} (docs/ untouched; --write-docs to update them)")


def _write_results(report: str) -> None:
    """Replace the results block of docs/simulator.md (between the bench markers)."""
    start, end = "<!-- bench/sim.py results: start -->", "<!-- bench/sim.py results: end -->"
    text = DOC.read_text() if DOC.exists() else f"# Simulator\n\n{start}\n{end}\n"
    if start not in text:
        text += f"\n{start}\n{end}\n"
    head, rest = text.split(start, 1)
    tail = rest.split(end, 1)[1]
    DOC.write_text(f"{head}{start}\n{report}\n{end}{tail}")


if __name__ == "__main__":
    main()
