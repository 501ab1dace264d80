"""Both split points side by side: receiver latency and bytes per V2V message.

    .venv/bin/python bench/split.py --weights backbone=RUN_A extractor=RUN_B [--frames 6] [--threads 2]

For each set of weights, on simulated 3-agent frames (receiver + 2 senders, HDL-64 multilane and
VLP-16 intersection): the receiver's own encode (points -> exchanged map), then everything the
receiver does once the sender maps have arrived: bring them into its grid (warp, or mask for
aligned maps), F-Cooper fusion, whatever runs after fusion (RPN + head, or head only) and
decoding with rotated NMS.  Bytes: the signed sparse16 + zstd message of one sender map.
Targets (docs/benchmarks.md): own encode <= 150 ms; warp + fusion + after-fusion + NMS <= 60 ms
(2 threads, idle machine).
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from coff.eval.bandwidth import wire_bytes
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import fuse_maps, sender_clouds, sender_transforms
from coff.model.detector import load_detector, trained_fusion
from coff.sim.simulate import SimConfig, simulate_scenario


def median_ms(fn, repeats: int = 5) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def frames(n: int) -> list:
    out = []
    for scenario, lidar in (("multilane", "hdl64"), ("intersection", "vlp16")):
        sim = SimConfig(scenario=scenario, lidar=lidar, n_senders=2, n_frames=max(1, n // 2), seed=99, split="test")
        out += list(simulate_scenario(sim))
    return out[:n]


@torch.no_grad()
def measure(weights: str, scenes: list) -> dict:
    detector = load_detector(weights)
    cfg = FusionConfig(**{k: v for k, v in trained_fusion(weights).items() if k in ("align", "resample")})
    grid = detector.cfg.grid
    encode, after, sizes = [], [], []
    for frame in scenes:
        receiver, senders = frame.receiver, frame.senders[:2]
        T = sender_transforms(receiver, senders)
        own = torch.from_numpy(receiver.points)
        encode.append(median_ms(lambda: detector.encode(own)))
        clouds = [torch.from_numpy(np.ascontiguousarray(c)) for c in sender_clouds(senders, T, grid, cfg)]
        sender_maps = list(detector.encode_batch(clouds))
        own_map = detector.encode(own)

        def receive():
            fused, _ = fuse_maps(own_map, sender_maps, T, grid, "fcooper", cfg)
            detector.decode(detector.head(fused[None]), score_threshold=0.1, nms_iou=cfg.nms_iou)

        after.append(median_ms(receive))
        sizes += [wire_bytes(m, grid) for m in sender_maps]
    return {"split": detector.cfg.split, "align": cfg.align, "encode_ms": statistics.median(encode),
            "after_ms": statistics.median(after), "bytes": float(np.mean(sizes))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", nargs="+", required=True, help="LABEL=WEIGHTS pairs")
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenes = frames(args.frames)
    print(f"{len(scenes)} frames, {args.threads} threads\n")
    print("| weights | split | align | own encode (ms) | warp + fusion + after fusion + NMS (ms) | bytes / message |")
    print("|---|---|---|---|---|---|")
    for item in args.weights:
        label, weights = item.split("=", 1)
        r = measure(weights, scenes)
        print(f"| {label} | {r['split']} | {r['align']} | {r['encode_ms']:.1f} | {r['after_ms']:.1f} | {r['bytes']:,.0f} |")
    print("\ntargets: own encode <= 150 ms; warp + fusion + after fusion + NMS <= 60 ms")


if __name__ == "__main__":
    main()
