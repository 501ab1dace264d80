"""AP@0.5 of F-Cooper and CoFF when sender maps cross the wire in each encoding (issue #5 target).

Every sender map is encoded with coff.v2v.message.encode_message (with zstd), decoded back, then
warped and fused exactly as the receiver node does (coff.fusion.pipeline.fuse_maps).  The AP is
over all scores, detections sorted across the whole split (coff.eval.metrics).

    .venv/bin/python bench/encoding_ap.py --data report/data --split test
"""
from __future__ import annotations

import argparse
import statistics
import sys

import numpy as np
import torch
from tqdm import tqdm

from coff.data.opv2v import OPV2VDataset
from coff.eval.experiments import EvalConfig, counted_gt
from coff.eval.metrics import FrameEval, evaluate
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import fuse_maps, select_senders, sender_transforms
from coff.geometry.transforms import matrix_to_pose
from coff.model.detector import load_detector
from coff.v2v.message import DEFAULT_ENCODING, ENCODINGS, decode_message, encode_message

BUDGET_BYTES = 2.7e6 / 8  # 27 Mbit/s at 10 Hz


def round_trip(detector, fmap: torch.Tensor, pose: np.ndarray, encoding: str) -> tuple[torch.Tensor, int]:
    """Encode one map for the wire and decode it back -> (map, bytes on the air)."""
    data = encode_message(fmap, sender=1, seq=0, gen_ns=0, scenario="bench", frame="0",
                          pose=matrix_to_pose(pose), grid=detector.cfg.grid, model=detector.model_id,
                          encoding=encoding, compression="zstd")
    _, decoded = decode_message(data)
    return torch.from_numpy(decoded), len(data)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--weights", default="default")
    parser.add_argument("--max-frames", type=int, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(2)
    detector = load_detector(args.weights)
    fusion_cfg, eval_cfg = FusionConfig(), EvalConfig()
    dataset = OPV2VDataset(args.data, args.split)
    n = len(dataset) if args.max_frames is None else min(args.max_frames, len(dataset))
    methods = ("fcooper", "coff")
    frames = {(m, e): [] for m in methods for e in ENCODINGS}
    sizes = {e: [] for e in ENCODINGS}
    with torch.no_grad():
        for i in tqdm(range(n), desc="encodings", unit="frame"):
            frame = dataset[i]
            gt, _ = counted_gt(frame, detector.cfg.grid, eval_cfg)
            senders = select_senders(frame, fusion_cfg)
            agents = [frame.receiver, *senders]
            maps = detector.encode_batch([torch.from_numpy(a.points) for a in agents])
            transforms = sender_transforms(frame.receiver, senders)
            for encoding in ENCODINGS:
                wired = [round_trip(detector, maps[k + 1], s.pose, encoding) for k, s in enumerate(senders)]
                sizes[encoding] += [b for _, b in wired]
                for method in methods:
                    fused, _ = fuse_maps(maps[0], [m for m, _ in wired], transforms, detector.cfg.grid,
                                         method, fusion_cfg)
                    det = detector.decode(detector.head(fused[None]), score_threshold=0.05)[0]
                    frames[(method, encoding)].append(FrameEval.from_detections(det, gt))
    print(f"{n} frames of {args.data}/{args.split}; AP@0.5 (BEV) over all scores; zstd; budget "
          f"{BUDGET_BYTES / 1e3:.1f} kB per message")
    print("| encoding | mean kB/msg | max kB/msg | fits 2.7 Mbit | " + " | ".join(
        f"{m} AP | Δ vs dense32 (pts)" for m in methods) + " |")
    print("|---" * (4 + 2 * len(methods)) + "|")
    ref = {m: evaluate(frames[(m, "dense32")])["all"]["ap"] for m in methods}
    for encoding in ENCODINGS:
        mean_kb, max_kb = statistics.mean(sizes[encoding]) / 1e3, max(sizes[encoding]) / 1e3
        cells = []
        for m in methods:
            ap = evaluate(frames[(m, encoding)])["all"]["ap"]
            cells += [f"{ap:.4f}", f"{100 * (ap - ref[m]):+.2f}"]
        mark = " (default)" if encoding == DEFAULT_ENCODING else ""
        print(f"| {encoding}{mark} | {mean_kb:.1f} | {max_kb:.1f} | {'yes' if max_kb * 1e3 <= BUDGET_BYTES else 'no'} | "
              + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
