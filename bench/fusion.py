"""Warp + fusion timings at the default grid, and the scale of S (both readings) on encoder maps.

    .venv/bin/python bench/fusion.py                       # timings + S on simulated frames
    .venv/bin/python bench/fusion.py --weights runs/x      # S with trained weights
    .venv/bin/python bench/fusion.py --skip-s --device cuda

Target (docs/fusion.md): warp + CoFF fusion of two (128, 100, 88) maps <= 15 ms on the 2-core CPU.
"""
from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np
import torch

from coff.fusion.coff import CoFFFusion, similarity
from coff.fusion.config import FusionConfig
from coff.fusion.maxout import FCooperFusion
from coff.fusion.pipeline import fuse_maps, select_senders, sender_transforms
from coff.fusion.warp import warp_to_receiver
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import pose_to_matrix, sender_to_receiver


def timed(fn, repeats: int, device: torch.device) -> tuple[float, float, float]:
    """(min wall, median wall, median process CPU) ms of ``fn()`` after two warm-up calls.

    On a CPU shared with other jobs the wall time mostly measures waiting; with one thread the
    process CPU time is close to the wall time the same call takes on an idle machine.
    """
    for _ in range(2):
        fn()
    times, cpu_times = [], []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start, cpu_start = time.perf_counter(), time.process_time()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append((time.perf_counter() - start) * 1e3)
        cpu_times.append((time.process_time() - cpu_start) * 1e3)
    return min(times), statistics.median(times), statistics.median(cpu_times)


def sparse_map(generator: torch.Generator, grid: BEVGrid, device, occupied: float = 0.3) -> torch.Tensor:
    """(128, H, W) non-negative map, zero on ~(1 - occupied) of the cells like an encoder map."""
    H, W = grid.map_shape
    values = torch.rand(128, H, W, generator=generator)
    cells = torch.rand(H, W, generator=generator) < occupied
    return (values * cells).to(device)


def bench_timings(device: torch.device, repeats: int) -> list[tuple[str, tuple[float, float, float]]]:
    grid = BEVGrid()
    g = torch.Generator().manual_seed(0)
    receiver, sender = sparse_map(g, grid, device), sparse_map(g, grid, device)
    T = sender_to_receiver(pose_to_matrix([25.0, 6.0, 1.8, 0.0, 160.0, 0.0]), pose_to_matrix([0, 0, 1.8, 0, 0, 0]))
    warped, mask = warp_to_receiver(sender, T, grid)
    rows = [("warp_to_receiver (1 sender)", timed(lambda: warp_to_receiver(sender, T, grid), repeats, device))]
    for name, strategy in (("fcooper fuse", FCooperFusion()),
                           ("coff fuse (mean_l2)", CoFFFusion(FusionConfig(s_mode="mean_l2"))),
                           ("coff fuse (per_channel)", CoFFFusion(FusionConfig(s_mode="per_channel")))):
        rows.append((name, timed(lambda: strategy.fuse(receiver, [warped], [mask]), repeats, device)))
    for s_mode in ("mean_l2", "per_channel"):
        cfg = FusionConfig(s_mode=s_mode)
        rows.append((f"fuse_maps coff, warp + fuse ({s_mode})",
                     timed(lambda: fuse_maps(receiver, [sender], [T], grid, "coff", cfg), repeats, device)))
    senders3 = [sparse_map(g, grid, device) for _ in range(3)]
    rows.append(("fuse_maps coff, 3 senders (mean_l2)",
                 timed(lambda: fuse_maps(receiver, senders3, [T] * 3, grid, "coff", FusionConfig()), repeats, device)))
    return rows


def bench_s_scale(weights: str, frames: int, device: torch.device) -> None:
    """Encode simulated frames and print S / X of both readings for every receiver-sender pair."""
    from coff.model.detector import load_detector
    from coff.sim.simulate import SimConfig, simulate_scenario

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        detector = load_detector(weights, device=device)
    print(f"\nS on encoder maps: weights={weights!r} model_id={detector.model_id}")
    scenes = [("multilane", "hdl64"), ("intersection", "vlp16"), ("parking", "vlp16")]
    records = {"mean_l2": [], "per_channel": []}
    fractions = []
    for k, (scenario, lidar) in enumerate(scenes):
        sim = SimConfig(scenario=scenario, lidar=lidar, n_frames=frames, n_senders=2, split="test", seed=k)
        for frame in simulate_scenario(sim):
            senders = select_senders(frame, FusionConfig())
            with torch.no_grad():
                maps = detector.encode_batch([torch.from_numpy(a.points) for a in [frame.receiver] + senders])
            for sender_map, T in zip(maps[1:], sender_transforms(frame.receiver, senders)):
                warped, mask = warp_to_receiver(sender_map, T, detector.cfg.grid)
                if not mask.any():
                    continue
                fractions.append(float(mask.float().mean()))
                for s_mode in records:
                    records[s_mode].append(similarity(maps[0], warped, mask, s_mode).cpu().numpy())
    cfg = FusionConfig()
    print(f"{len(fractions)} receiver-sender pairs; A_o/A median {np.median(fractions):.3f} "
          f"(min {min(fractions):.3f}, max {max(fractions):.3f})")
    print(f"{'s_mode':<12} {'S p5':>9} {'S p50':>9} {'S p95':>9}   share S<t1 / t1<=S<t2 / S>=t2")
    for s_mode, values in records.items():
        s = np.concatenate(values)
        shares = [np.mean(s < cfg.t1), np.mean((s >= cfg.t1) & (s < cfg.t2)), np.mean(s >= cfg.t2)]
        print(f"{s_mode:<12} {np.percentile(s, 5):9.4f} {np.percentile(s, 50):9.4f} {np.percentile(s, 95):9.4f}"
              f"   {shares[0]:.2f} / {shares[1]:.2f} / {shares[2]:.2f}")
    cell_norms = []
    with torch.no_grad():  # scale of a single occupied cell's feature vector, for reference
        frame = next(simulate_scenario(SimConfig(scenario="multilane", lidar="hdl64", n_frames=1, split="test")))
        m = detector.encode(torch.from_numpy(frame.receiver.points))
        occupied = m.abs().sum(0) > 0
        cell_norms = torch.linalg.vector_norm(m[:, occupied], dim=0)
    print(f"occupied cells {occupied.float().mean():.3f} of the map; feature-vector L2 norm median "
          f"{cell_norms.median():.3f}, per-channel value median {m[:, occupied].median():.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (the target machine has 2)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--weights", default="default")
    parser.add_argument("--frames", type=int, default=4, help="simulated frames per scenario for S")
    parser.add_argument("--skip-s", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"warp + fusion at the default grid, maps (128, 100, 88), device {device}, {args.threads} threads")
    print(f"  {'':<42} {'min ms':>8} {'median ms':>10} {'cpu ms':>8}")
    for name, (best, median, cpu) in bench_timings(device, args.repeats):
        print(f"  {name:<42} {best:8.2f} {median:10.2f} {cpu:8.2f}")
    if not args.skip_s:
        bench_s_scale(args.weights, args.frames, device)


if __name__ == "__main__":
    main()
