"""Free-space plausibility check (coff.fusion.defence): speed, false rejections of real cars, fakes caught.

    .venv/bin/python bench/defence.py                 # vlp16 + hdl64, 3 frames each
    .venv/bin/python bench/defence.py --frames 2 --repeats 30

For every simulated frame (intersection, seed 1, test split) the receiver's own point cloud checks
(a) the ground-truth boxes within ``--range`` m used as detections (honest: every refutation is a
false rejection; "jit" repeats it with each box moved like a detector's error: centre +- 0.3 m,
yaw +- 0.05 rad, sizes +- 5 %, one sigma) and (b) ``--fakes`` fake cars placed in open road space
the receiver sees (no GT car near, no return standing inside, road returns under it; fewer are
placed where the road has no such room): each refuted fake is a caught spoof.
Rows: the default config, then the other rule and ``solid_fraction`` 1.0 (the whole box height; with
rule "traverse" that is the brief's literal geometry).  "seen" counts the fakes that at least
``min_rays`` of the receiver's rays reach (the others are hidden from it or between its beams, so no
free-space check can refute them).

Timings are one-thread CPU: median wall and median process-CPU ms of ``filter_detections`` given a
prebuilt ``RayIndex`` (one sort per frame serves every sender), and of ``points_by_azimuth``.
Target: <= 10 ms per sender's worth of boxes (up to 100) on the 2-core CPU.  The last lines time a
stress case: 100 boxes all within 3-15 m of the receiver (more than fit on a road; every near box in
open space holds thousands of the receiver's rays).  Prints; writes nothing.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from coff.data.types import Detections  # noqa: E402
from coff.fusion.defence import (DefenceConfig, filter_detections, points_by_azimuth,  # noqa: E402
                                 rays_through_boxes)
from coff.geometry.boxes import points_in_boxes  # noqa: E402
from coff.sim.simulate import SimConfig, simulate_scenario  # noqa: E402

FAKE_SIZE = (4.5, 1.9, 1.6)  # l, w, h of a fake car


def timed(fn, repeats: int) -> tuple[float, float]:
    """(median wall, median process CPU) ms of ``fn()`` after two warm-up calls."""
    for _ in range(2):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        start, cpu_start = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - cpu_start) * 1e3)
    return statistics.median(wall), statistics.median(cpu)


def _occupancy(points: np.ndarray, cell: float, half: float) -> np.ndarray:
    """(n, n) bool BEV cells of ``cell`` metres over [-half, half)^2 holding a point."""
    n = int(round(2 * half / cell))
    ij = np.floor((points[:, :2] + half) / cell).astype(np.int64)
    ij = ij[((ij >= 0) & (ij < n)).all(axis=1)]
    grid = np.zeros((n, n), dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    return grid


def fake_boxes(points: np.ndarray, gt: np.ndarray, ground_z: float, count: int, rng: np.random.Generator,
               r_range: tuple[float, float] = (8.0, 40.0)) -> np.ndarray:
    """``count`` fake cars on the road in space the receiver sees free (rejection sampling).

    A candidate is kept when no GT car (seen or not) is near, no receiver return above the road
    lies within 0.5 m of it, and at least 3 road returns lie under it.
    """
    l, w, h = FAKE_SIZE
    radius = np.hypot(l, w) / 2
    gt_radius = np.hypot(gt[:, 3], gt[:, 4]) / 2
    cell, half = 0.2, r_range[1] + 10.0
    standing = _occupancy(points[points[:, 2] > ground_z + 0.1], cell, half)
    road = points[np.abs(points[:, 2] - ground_z) <= 0.08]
    # Sample offsets covering the footprint grown by 0.5 m, finer than the occupancy cells.
    gl, gw = np.meshgrid(np.arange(-l / 2 - 0.5, l / 2 + 0.51, cell / 2),
                         np.arange(-w / 2 - 0.5, w / 2 + 0.51, cell / 2))
    offsets = np.stack([gl.ravel(), gw.ravel()], axis=1)
    chosen: list[np.ndarray] = []
    for _ in range(500 * count):
        if len(chosen) == count:
            break
        r, az, yaw = rng.uniform(*r_range), rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi)
        box = np.array([r * np.cos(az), r * np.sin(az), ground_z + h / 2, l, w, h, yaw])
        if len(gt) and np.any(np.hypot(*(gt[:, :2] - box[:2]).T) < gt_radius + radius + 0.5):
            continue  # a real car is near
        if any(np.hypot(*(c[:2] - box[:2])) < 2 * radius + 0.5 for c in chosen):
            continue  # fakes do not overlap each other
        c, s = np.cos(yaw), np.sin(yaw)
        xy = box[:2] + offsets @ np.array([[c, s], [-s, c]])
        ij = np.floor((xy + half) / cell).astype(np.int64)
        if standing[ij[:, 0], ij[:, 1]].any():
            continue  # something the receiver sees stands there
        near = road[np.abs(road[:, 0] - box[0]) + np.abs(road[:, 1] - box[1]) < radius + 1]
        if points_in_boxes(near, box[None], margin=0.1).sum() < 3:
            continue  # the receiver does not see the road surface under it
        chosen.append(box)
    return np.array(chosen).reshape(-1, 7)


def bench_lidar(lidar: str, frames: int, configs: list[DefenceConfig], n_fakes: int, max_range: float,
                repeats: int) -> list[dict]:
    sim = SimConfig(scenario="intersection", lidar=lidar, n_senders=1, n_frames=frames, seed=1, split="test")
    ground_z = -sim.lidar_model.mount_height
    rng = np.random.default_rng(0)
    rows = {id(cfg): dict(lidar=lidar, rule=cfg.rule, solid=cfg.solid_fraction, points=[], gt=0, gt_refuted=0,
                          jit_refuted=0, fakes=0, fakes_seen=0, fakes_refuted=0, ms_gt=[], cpu_gt=[],
                          ms_fake=[], cpu_fake=[], ms_index=[], n_gt=[])
            for cfg in configs}
    for frame in simulate_scenario(sim):
        points = frame.receiver.points
        gt = frame.gt_in_receiver_frame()
        gt = gt[np.hypot(gt[:, 0], gt[:, 1]) < max_range][:100]  # at most a detector's 100 boxes
        fakes = fake_boxes(points, frame.gt_in_receiver_frame(), ground_z, n_fakes, rng)
        honest = Detections(gt, np.full(len(gt), 0.9))
        jitter = gt.copy()
        jitter[:, :2] += rng.normal(0.0, 0.3, (len(gt), 2))
        jitter[:, 3:6] *= rng.normal(1.0, 0.05, (len(gt), 3))
        jitter[:, 6] += rng.normal(0.0, 0.05, len(gt))
        jittered = Detections(jitter, np.full(len(gt), 0.9))
        spoof = Detections(fakes, np.full(len(fakes), 0.9))
        index = points_by_azimuth(points)
        index_ms = timed(lambda: points_by_azimuth(points), repeats)[0]
        for cfg in configs:
            row = rows[id(cfg)]
            row["points"].append(len(points))
            row["ms_index"].append(index_ms)
            row["n_gt"].append(len(gt))
            _, removed = filter_detections(honest, index, cfg)
            row["gt"] += len(gt)
            row["gt_refuted"] += int(removed.sum())
            row["jit_refuted"] += int(filter_detections(jittered, index, cfg)[1].sum())
            _, removed = filter_detections(spoof, index, cfg)
            row["fakes"] += len(fakes)
            row["fakes_seen"] += int((rays_through_boxes(index, fakes, cfg)[1] >= cfg.min_rays).sum())
            row["fakes_refuted"] += int(removed.sum())
            wall, cpu = timed(lambda: filter_detections(honest, index, cfg), repeats)
            row["ms_gt"].append(wall)
            row["cpu_gt"].append(cpu)
            wall, cpu = timed(lambda: filter_detections(spoof, index, cfg), repeats)
            row["ms_fake"].append(wall)
            row["cpu_fake"].append(cpu)
    return list(rows.values())


def stress(lidar: str, repeats: int, cfg: DefenceConfig) -> tuple[float, float]:
    """(median wall, median CPU) ms of filter_detections on 100 random boxes 3-15 m from the receiver."""
    sim = SimConfig(scenario="intersection", lidar=lidar, n_senders=1, n_frames=1, seed=1, split="test")
    frame = next(iter(simulate_scenario(sim)))
    rng = np.random.default_rng(1)
    r, az = rng.uniform(3.0, 15.0, 100), rng.uniform(-np.pi, np.pi, 100)
    l, w, h = FAKE_SIZE
    ground_z = -sim.lidar_model.mount_height
    boxes = np.stack([r * np.cos(az), r * np.sin(az), np.full(100, ground_z + h / 2), np.full(100, l),
                      np.full(100, w), np.full(100, h), rng.uniform(-np.pi, np.pi, 100)], axis=1)
    index = points_by_azimuth(frame.receiver.points)
    dets = Detections(boxes, np.full(100, 0.9))
    return timed(lambda: filter_detections(dets, index, cfg), repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--fakes", type=int, default=20)
    parser.add_argument("--range", type=float, default=70.0, help="GT boxes nearer than this are the honest detections")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--lidars", nargs="+", default=["vlp16", "hdl64"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    base = DefenceConfig()
    other = "traverse" if base.rule == "carve" else "carve"
    configs = [dataclasses.replace(base, rule=rule, solid_fraction=solid)
               for rule in (base.rule, other) for solid in dict.fromkeys((base.solid_fraction, 1.0))]
    rows = []
    for lidar in args.lidars:
        rows += bench_lidar(lidar, args.frames, configs, args.fakes, args.range, args.repeats)
    print(f"filter_detections, one thread, {args.frames} intersection frames per LiDAR; ms = median wall "
          f"(median process CPU) per call, worst frame; index = points_by_azimuth once per frame")
    header = (f"{'lidar':6} {'rule':8} {'solid':>5} {'points':>7} {'index ms':>9} {'GT boxes':>8} {'GT ms':>13} "
              f"{'GT refuted':>10} {'false rej':>9} {'jit':>4} {'fake ms':>13} {'fakes: seen, refuted / placed':>29}")
    print(header)
    print("-" * len(header))
    for r in rows:
        gt_ms = f"{max(r['ms_gt']):.2f} ({max(r['cpu_gt']):.2f})"
        fake_ms = f"{max(r['ms_fake']):.2f} ({max(r['cpu_fake']):.2f})"
        share = r["gt_refuted"] / max(r["gt"], 1)
        print(f"{r['lidar']:6} {r['rule']:8} {r['solid']:5.2f} {int(np.mean(r['points'])):7d} "
              f"{max(r['ms_index']):9.2f} "
              f"{r['gt']:8d} {gt_ms:>13} {r['gt_refuted']:10d} {share:9.1%} {r['jit_refuted']:4d} {fake_ms:>13} "
              f"{r['fakes_seen']:>10d}, {r['fakes_refuted']:>4d} / {r['fakes']:<4d}")
    for lidar in args.lidars:
        for cfg in configs[::len(configs) // 2]:
            wall, cpu = stress(lidar, args.repeats, cfg)
            print(f"stress {lidar:6} {cfg.rule:8}: 100 boxes within 3-15 m, {wall:.2f} ms ({cpu:.2f} CPU)")


if __name__ == "__main__":
    main()
