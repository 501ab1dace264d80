"""Training-step benchmark: ms per sample of today's path against the faster one, in one run.

    .venv/bin/python bench/train_step.py --data data/train_v4 [--split train] [--steps 6]

A step is what `coff train` does for one batch of 2 frames: read the frames, augment them (GT sampling,
flip/rotate/scale, point drop, intensity jitter), encode every agent, fuse (F-Cooper, sender maps
warped: `align: features`), RPN + head, loss, backward, AdamW.  The model is coff/configs/retrain_360.yaml
(the extractor split every shipped method uses).  Three ways of running it are timed:

* **before** (the loop as it was): every step reads its frames from the dataset (YAML + PCD), one
  process with 2 torch threads;
* **cached, 1 thread**: frames come from the frame cache (coff.data.cache), one process, 1 thread;
* **cached, 2 runs x 1 thread side by side**: two such processes at once (two runs of a study);
* the same two with ``train.precision: bf16`` (the forward pass under bfloat16 autocast, loss and
  weights in fp32), which needs a CPU with AVX512-BF16 or AMX to be faster.

It prints the ms per sample of each (for side by side: wall time / samples of both runs), the ratio to
before, and the step's FLOPs as a share of this machine's fp32 matmul peak at the same threads.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import torch
from torch.utils.data import Subset


def build(data: str, split: str, frames: int, cache: bool, precision: str = "fp32", grid: str = "360"):
    from coff.data.cache import cached
    from coff.data.opv2v import OPV2VDataset
    from coff.fusion.config import FusionConfig
    from coff.model.config import load_config
    from coff.model.detector import CooperativeDetector
    from coff.train.dataset import Realism, TrainFrames
    from coff.train.loop import FrameLoss

    model_cfg, train_cfg = load_config("coff/configs/retrain_360.yaml")
    if grid == "front":  # the paper's front crop, the grid every weights file had before the 360-degree one
        import dataclasses

        from coff.geometry.grid import BEVGrid

        model_cfg = dataclasses.replace(model_cfg, grid=BEVGrid(x_range=(0.0, 70.4)))
    full = OPV2VDataset(data, split)
    subset = Subset(full, list(range(0, len(full), max(1, len(full) // frames)))[:frames])  # the same frames every way
    source = cached(subset, max_gb=4.0) if cache else subset
    torch.manual_seed(0)
    detector = CooperativeDetector(model_cfg)
    objective = FrameLoss(detector, "fcooper", FusionConfig(align="features"), precision=precision)
    dataset = TrainFrames(source, 0, True, Realism.of(train_cfg))
    dataset.object_bank()
    optimizer = torch.optim.AdamW(detector.parameters(), lr=1e-4)
    return dataset, objective, optimizer


def one_step(dataset, objective, optimizer, k: int) -> None:
    n = len(dataset)
    frames = [dataset[((2 * k) % n, k)], dataset[((2 * k + 1) % n, k)]]
    losses = objective(frames)
    optimizer.zero_grad(set_to_none=True)
    losses["total"].backward()
    optimizer.step()


def worker(args) -> dict:
    """Time ``args.steps`` steps after warming the cache (every frame read once) and one step."""
    torch.set_num_threads(args.threads)
    dataset, objective, optimizer = build(args.data, args.split, args.frames, args.cache, args.precision, args.grid)
    if args.cache:
        for i in range(len(dataset)):
            dataset.frames[i]
    one_step(dataset, objective, optimizer, 0)
    start = time.perf_counter()
    for k in range(1, args.steps + 1):
        one_step(dataset, objective, optimizer, k)
    wall = time.perf_counter() - start
    return {"ms_per_step": 1e3 * wall / args.steps, "samples": 2 * args.steps, "wall_s": wall}


def step_flops(args) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    dataset, objective, optimizer = build(args.data, args.split, 2, True)
    counter = FlopCounterMode(display=False)
    with counter:
        one_step(dataset, objective, optimizer, 0)
    return float(counter.get_total_flops())


def matmul_peak(threads: int, n: int = 2048) -> float:
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(5))
    return 2 * n ** 3 / best / 1e9


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def spawn(args, threads: int, cache: bool, copies: int, precision: str = "fp32",
          grid: str = "360") -> tuple[list[dict], float]:
    cmd = [sys.executable, __file__, "--worker", "--data", args.data, "--split", args.split, "--frames",
           str(args.frames), "--steps", str(args.steps), "--threads", str(threads), "--precision", precision,
           "--grid", grid]
    cmd += ["--cache"] if cache else []
    start = time.perf_counter()
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) for _ in range(copies)]
    results = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    return results, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="train")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cache", action="store_true")
    parser.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    parser.add_argument("--grid", choices=("360", "front"), default="360",
                        help="the grid every row runs on (a last row runs the other one, side by side too)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args)))
        return
    before, _ = spawn(args, threads=2, cache=False, copies=1)
    alone, _ = spawn(args, threads=1, cache=True, copies=1)
    pair, _ = spawn(args, threads=1, cache=True, copies=2)
    alone_bf16, _ = spawn(args, threads=1, cache=True, copies=1, precision="bf16")
    pair_bf16, _ = spawn(args, threads=1, cache=True, copies=2, precision="bf16")
    other = "front" if args.grid == "360" else "360"
    pair_other, _ = spawn(args, threads=1, cache=True, copies=2, grid=other)
    flops = step_flops(args)
    peak1, peak2 = matmul_peak(1), matmul_peak(2)
    rows = [("before: read every step, 1 run x 2 threads", before[0]["ms_per_step"], 1, peak2),
            ("cached, 1 run x 1 thread", alone[0]["ms_per_step"], 1, peak1),
            # side by side, per sample of the machine: both runs' samples over the slower run's time
            ("cached, 2 runs x 1 thread side by side", max(r["ms_per_step"] for r in pair), 2, peak2),
            ("cached, bf16, 1 run x 1 thread", alone_bf16[0]["ms_per_step"], 1, peak1),
            ("cached, bf16, 2 runs x 1 thread side by side", max(r["ms_per_step"] for r in pair_bf16), 2, peak2),
            (f"cached, 2 runs x 1 thread side by side, {other} grid", max(r["ms_per_step"] for r in pair_other), 2,
             None)]  # another grid, other FLOPs: no share of the peak
    base = rows[0][1] / 2
    print(f"step: batch 2 frames, F-Cooper, align features, extractor split; {flops / 1e9:.1f} GFLOP per step; "
          f"fp32 matmul peak {peak1:.0f} GFLOP/s (1 thread), {peak2:.0f} GFLOP/s (2 threads)")
    # the bf16 rows' share is still of the fp32 peak: what the same FLOPs would take in fp32
    print("| way of running | ms per step | ms per sample (machine) | vs before | share of fp32 matmul peak |")
    print("|---|---|---|---|---|")
    for name, ms_step, runs, peak in rows:
        per_sample = ms_step / 2 / runs
        share = "–" if peak is None else f"{runs * flops / (ms_step / 1e3) / 1e9 / peak:.0%}"
        print(f"| {name} | {ms_step:.0f} | {per_sample:.0f} | {base / per_sample:.2f}x | {share} |")


if __name__ == "__main__":
    main()
