"""The receiver's inference warp against the grid_sample path before it, and the fusion, in one run (issue #27).

    .venv/bin/python bench/fusion_paths.py --threads 2 --repeats 15 [--malloc default]

On the 360° grid (128 x 100 x 176) with synthetic sparse maps (``--occupancy``: the share of cells
with features; the default message's maps are about 11 % occupied), for 1 and 3 senders:

* warp: ``grid_sample`` on the padded maps (what training runs, and inference ran before) against
  ``coff.fusion.warp.warp_batch`` in inference (``sparse_bilinear``: only cells that read an occupied cell);
* F-Cooper's and CoFF's fusion of the warped maps (no before: the code is unchanged; run with
  ``--malloc default`` and without to see what the allocator does to them).

Median ms over ``--repeats`` interleaved calls after two warm-ups; ``x`` = before / now.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from coff.fusion import warp
from coff.fusion.coff import CoFFFusion
from coff.fusion.maxout import FCooperFusion
from coff.geometry.grid import BEVGrid
from coff.model.runtime import keep_freed_memory

MOTIONS = ((0.3, 12.3, -4.1), (1.57, -20.0, 7.7), (3.0, 5.0, 30.0))  # yaw (rad), tx, ty (m)


def motion(yaw: float, tx: float, ty: float) -> np.ndarray:
    T = np.identity(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = (tx, ty)
    return T


def grid_sample_warp(maps: torch.Tensor, transforms, grid: BEVGrid) -> torch.Tensor:
    """The dense path of warp_batch (training's, and inference's before the sparse blend)."""
    H, W = grid.map_shape
    Hp, Wp = warp._next_pow2(H), warp._next_pow2(W)
    sample, mask = warp._sampling_grid(transforms, grid, (Hp, Wp), maps.device)
    out = F.grid_sample(warp._padded(maps, Hp, Wp), sample, mode="bilinear", padding_mode="zeros",
                        align_corners=False)
    return out.mul_(mask[:, None].to(out.dtype))


def cases(receiver, maps, transforms, grid):
    """name -> (before or None, now) callables."""
    warped, masks = warp.warp_batch(maps, transforms, grid)
    out = {}
    for k in (1, 3):
        out[f"warp, {k} sender(s)"] = (lambda k=k: grid_sample_warp(maps[:k], transforms[:k], grid),
                                       lambda k=k: warp.warp_batch(maps[:k], transforms[:k], grid))
        for fusion in (FCooperFusion(), CoFFFusion()):
            out[f"{fusion.name} fusion, {k} sender(s)"] = (
                None, lambda f=fusion, k=k: f.fuse_with_info(receiver, list(warped[:k]), list(masks[:k])))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--malloc", choices=("tuned", "default"), default="tuned",
                        help="tuned: glibc keeps freed maps for reuse (coff.model.runtime.keep_freed_memory)")
    parser.add_argument("--occupancy", type=float, default=0.11, help="share of a sender map's cells with features")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.malloc == "tuned":
        keep_freed_memory()
    grid = BEVGrid()
    C, (H, W) = 128, grid.map_shape
    gen = torch.Generator().manual_seed(0)
    sparse = lambda share: (torch.relu(torch.randn(C, H, W, generator=gen))  # noqa: E731
                            * (torch.rand(1, H, W, generator=gen) < share))
    receiver = sparse(0.15)
    maps = torch.stack([sparse(args.occupancy) for _ in MOTIONS])
    transforms = [motion(*m) for m in MOTIONS]
    times: dict[tuple[str, str], list[float]] = {}
    with torch.inference_mode():
        runs = cases(receiver, maps, transforms, grid)
        for r in range(args.repeats + 2):
            for name, pair in runs.items():
                for label, fn in zip(("before", "now"), pair):
                    if fn is None:
                        continue
                    start = time.perf_counter()
                    fn()
                    if r >= 2:
                        times.setdefault((name, label), []).append(1e3 * (time.perf_counter() - start))
    print(f"bench/fusion_paths.py --threads {args.threads} --repeats {args.repeats} --occupancy {args.occupancy} "
          f"--malloc {args.malloc} (360-degree grid {C} x {H} x {W}, torch {torch.__version__})\n")
    print("| stage | before ms | now ms | x before / now |\n|---|---|---|---|")
    for name in runs:
        now = float(np.median(times[(name, "now")]))
        if (name, "before") in times:
            before = float(np.median(times[(name, "before")]))
            print(f"| {name} | {before:.1f} | {now:.1f} | {before / now:.2f}x |")
        else:
            print(f"| {name} | – | {now:.1f} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
