"""Bytes and AP@0.5 of every message setting (issue #20): spatial selection, channel codec, encodings.

Each sender map crosses the wire for real (coff.v2v.share.round_trip: compose, encode, compress,
decode, restore), then is warped and fused exactly as ``coff eval --message`` and the receiver node
do.  A run is METHOD=WEIGHTS (e.g. ``coff=coff_c32``); each detector encodes a frame once and
every setting reuses its maps.  AP is over all scores, detections sorted across the split
(coff.eval.metrics); Δ is the paired-bootstrap difference against METHOD on its shipped weights with
today's full map (``full`` = sparse16 + zstd, every occupied cell).

    .venv/bin/python bench/message_ap.py --data data/heldout --split test \\
        --runs fcooper=fcooper coff=coff fcooper=fcooper_c32 coff=coff_c32 \\
        --messages full sparse8 sparse16,select=0.3:2 sparse8,select=0.3:2
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch
from tqdm import tqdm

from coff.data.opv2v import OPV2VDataset
from coff.eval.encoding import encode_frame
from coff.eval.ground_truth import counted_gt
from coff.eval.metrics import FrameEval
from coff.eval.received import selected_senders
from coff.eval.records import EvalConfig
from coff.eval.stats import bootstrap_ci, paired_difference
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import decode_heads, fuse_maps, trained_alignment
from coff.model.detector import load_detector
from coff.v2v.share import MessageConfig

BUDGET_BYTES = 37_500  # issue #20: 0.3 Mbit per message


def parse_runs(specs: list[str]) -> list[tuple[str, str]]:
    runs = []
    for spec in specs:
        method, _, weights = spec.partition("=")
        if method not in ("fcooper", "coff_noenh", "coff", "attfuse") or not weights:
            raise SystemExit(f"--runs {spec!r}: expected METHOD=WEIGHTS with a map method (fcooper, coff, ...)")
        runs.append((method, weights))
    return runs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--runs", nargs="+", default=["fcooper=fcooper", "coff=coff"])
    parser.add_argument("--messages", nargs="+", default=["full", "sparse8", "sparse16,select=0.3:2"])
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--bootstrap", type=int, default=1000)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    runs = parse_runs(args.runs)
    messages = [MessageConfig.parse(m).name for m in args.messages]
    full = MessageConfig().name
    wanted = set(messages) | {full}
    for method in {m for m, _ in runs}:  # every method's reference: its shipped weights, today's full map
        if (method, method) not in runs:
            runs.append((method, method))
    detectors = {w: load_detector(w) for w in {w for _, w in runs}}
    # what coff eval fuses and decodes with: the default constants and caps, each weights' own alignment
    # (their YAML's fusion block records the training run, whose validation decoded at most 100 boxes)
    fusion = {w: FusionConfig(align=trained_alignment(w)) for w in detectors}
    eval_cfg = EvalConfig()
    dataset = OPV2VDataset(args.data, args.split)
    n = len(dataset) if args.max_frames is None else min(args.max_frames, len(dataset))
    evals = {(m, w, s): [] for m, w in runs for s in wanted}
    sizes = {(w, s): [] for w in detectors for s in wanted}
    with torch.no_grad():
        for i in tqdm(range(n), desc="messages", unit="frame"):
            frame = dataset[i]
            senders = selected_senders(frame, FusionConfig())
            for weights, detector in detectors.items():
                gt, _ = counted_gt(frame, detector.cfg.grid, eval_cfg)
                encoded = encode_frame(detector, frame, senders, fusion[weights])
                for setting in wanted:
                    got = encoded.with_message(setting)
                    received = list(got.received_maps())
                    sizes[(weights, setting)] += got.message_bytes
                    for method in {m for m, w in runs if w == weights}:
                        fused, _ = fuse_maps(got.maps[0], received, got.transforms, detector.cfg.grid, method,
                                             fusion[weights])
                        dets = decode_heads(detector, detector.head(fused[None]), fusion[weights],
                                            eval_cfg.cache_score_threshold)[0]
                        evals[(method, weights, setting)].append(FrameEval.from_detections(dets, gt))
    print(f"{n} frames of {args.data}/{args.split}; AP@0.5 (BEV, %) over all scores with its 95 % bootstrap "
          f"interval; Δ = AP − AP(METHOD on its shipped weights, {full}), paired bootstrap; target ≤ "
          f"{BUDGET_BYTES / 1e3:.1f} kB per message")
    print("| method | weights | message | mean kB/msg | p90 kB/msg | max kB/msg | AP@0.5 | Δ AP (pts) |")
    print("|---|---|---|---|---|---|---|---|")
    for method, weights in runs:
        ref = evals[(method, method, full)]
        for setting in [full] + [m for m in messages if m != full]:
            kb = np.asarray(sizes[(weights, setting)], dtype=float) / 1e3
            ap = bootstrap_ci(evals[(method, weights, setting)], n_resamples=args.bootstrap)
            diff = paired_difference(evals[(method, weights, setting)], ref, n_resamples=args.bootstrap)
            print(f"| {method} | {weights} | {setting} | {_stat(kb, np.mean)} | {_stat(kb, lambda v: np.percentile(v, 90))} "
                  f"| {_stat(kb, np.max)} | {_ap(ap)} | {_diff(diff)} |")
    return 0


def _stat(values: np.ndarray, fn) -> str:
    return f"{fn(values):.1f}" if len(values) else "-"


def _ap(ci: dict) -> str:
    interval = ci.get("ap_ci95")
    text = f"{100 * ci['ap']:.1f}"
    return text + (f" [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]" if interval else "")


def _diff(d: dict) -> str:
    interval = d.get("diff_ap_ci95")
    text = f"{100 * d['diff_ap']:+.1f}"
    return text + (f" [{100 * interval[0]:+.1f}, {100 * interval[1]:+.1f}]" if interval else "")


if __name__ == "__main__":
    sys.exit(main())
