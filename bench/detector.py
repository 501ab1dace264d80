"""Detector benchmark on this machine's CPU (2 threads) at the default grid.

    .venv/bin/python bench/detector.py [--data OPV2V_ROOT --split train] [--repeat 10]

Prints a markdown table: encoder+backbone for one agent, head+decode(+rotated NMS), the peak RSS
of training steps at batch 2 with 2 agents, and the backbone's GFLOP/s as a share of the
measured fp32 matmul throughput.  Without --data it uses toy frames (coff.train.synthetic) with
about as many in-range points as a simulated HDL-32 frame.
"""
from __future__ import annotations

import argparse
import resource
import statistics
import time

import numpy as np
import torch
from torch import nn

from coff.fusion.config import FusionConfig
from coff.model.config import load_config
from coff.model.detector import CooperativeDetector
from coff.train.loop import FrameLoss
from coff.train.synthetic import agent_pose, car_box, synthetic_frame


def timed(fn, repeat: int) -> tuple[float, float]:
    """(median, min) milliseconds of ``fn`` after one warm-up call."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times), min(times)


def toy_frames(n: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        boxes = np.stack([car_box(rng.uniform(5, 65), rng.uniform(-35, 35), rng.uniform(-np.pi, np.pi))
                          for _ in range(25)])
        poses = [agent_pose(0, 0, 0), agent_pose(25, 3, 0.3)]
        frames.append(synthetic_frame(boxes, poses, rng, points_per_box=400, ground_points=25000,
                                      ground_radius=70.0, timestamp=f"{k:06d}"))
    return frames


def conv_flops(model: nn.Module, run) -> float:
    """FLOPs (2 x multiply-adds) of every Conv2d / ConvTranspose2d during ``run()``."""
    total = [0.0]

    def hook(module, inputs, output):
        if isinstance(module, nn.ConvTranspose2d):
            spatial = inputs[0].shape[0] * inputs[0].shape[2] * inputs[0].shape[3]
        else:
            spatial = output.shape[0] * output.shape[2] * output.shape[3]
        k = module.kernel_size[0] * module.kernel_size[1]
        total[0] += 2.0 * spatial * k * module.in_channels * module.out_channels / module.groups

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    run()
    for h in handles:
        h.remove()
    return total[0]


def matmul_gflops(n: int = 2048, repeat: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    _, best = timed(lambda: a @ b, repeat)
    return 2 * n ** 3 / (best / 1e3) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="OPV2V-layout root to take real frames from")
    parser.add_argument("--split", default="train")
    parser.add_argument("--repeat", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    if args.data:
        from coff.data.opv2v import OPV2VDataset
        ds = OPV2VDataset(args.data, args.split)
        frames = [ds[i] for i in range(min(2, len(ds)))]
    else:
        frames = toy_frames(2)
    model_cfg, _ = load_config()
    torch.manual_seed(0)
    det = CooperativeDetector(model_cfg).eval()
    grid = model_cfg.grid
    points = torch.from_numpy(frames[0].receiver.points)
    in_range = int((grid.contains(frames[0].receiver.points[:, :2])).sum())

    rows = []
    with torch.no_grad():
        enc_med, enc_min = timed(lambda: det.encode(points), args.repeat)
        rows.append(("encoder+backbone, 1 agent", f"{enc_med:.1f} ms (min {enc_min:.1f})", "<= 150 ms"))
        bev = det.encode(points)[None]
        out = det.head(bev)
        head_med, head_min = timed(lambda: det.decode(det.head(bev)), args.repeat)
        rows.append(("head + decode + NMS (thr 0.1)", f"{head_med:.1f} ms (min {head_min:.1f})", "<= 30 ms"))
        worst_med, _ = timed(lambda: det.decode(out, score_threshold=0.0, pre_nms=1000), max(3, args.repeat // 3))
        rows.append(("decode + NMS, 1000 candidates", f"{worst_med:.1f} ms", "worst case"))
        flops = conv_flops(det.backbone, lambda: det.backbone(torch.zeros(1, model_cfg.pfn_channels, grid.ny, grid.nx),
                                                               torch.ones(1, grid.ny, grid.nx, dtype=torch.bool)))
        image = torch.rand(1, model_cfg.pfn_channels, grid.ny, grid.nx)
        occupied = torch.ones(1, grid.ny, grid.nx, dtype=torch.bool)
        bb_med, bb_min = timed(lambda: det.backbone(image, occupied), args.repeat)
    peak = matmul_gflops()
    achieved = flops / (bb_min / 1e3) / 1e9
    rows.append(("backbone conv GFLOP / forward", f"{flops / 1e9:.2f}", ""))
    rows.append(("backbone forward", f"{bb_med:.1f} ms (min {bb_min:.1f})", ""))
    rows.append(("backbone GFLOP/s vs fp32 matmul", f"{achieved:.1f} / {peak:.1f} = {achieved / peak:.0%}", ""))

    # training: batch 2 frames x 2 agents, maxout fusion, forward + backward + AdamW
    det.train()
    objective = FrameLoss(det, "fcooper", FusionConfig())
    optimizer = torch.optim.AdamW(det.parameters(), lr=1e-3)

    def train_step():
        losses = objective(frames[:2])
        optimizer.zero_grad()
        losses["total"].backward()
        optimizer.step()

    step_med, step_min = timed(train_step, max(3, args.repeat // 2))
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2
    rows.append(("train step, batch 2 x 2 agents", f"{step_med:.0f} ms (min {step_min:.0f})", ""))
    rows.append(("peak RSS (whole benchmark)", f"{rss_gb:.2f} GB", "<= 6 GB"))

    print(f"points per agent: {len(points)} ({in_range} in the grid), threads: {torch.get_num_threads()}, "
          f"grid {grid.nx}x{grid.ny} pillars -> map {grid.map_shape}, params "
          f"{sum(p.numel() for p in det.parameters()) / 1e6:.2f} M")
    print("| measure | value | target |\n|---|---|---|")
    for name, value, target in rows:
        print(f"| {name} | {value} | {target} |")


if __name__ == "__main__":
    main()
