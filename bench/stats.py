"""Bootstrap-interval cost: summary_intervals on a synthetic 300-frame, 7-method split (B = 1000).

usage: python bench/stats.py [--frames 300] [--resamples 1000]
Prints the seconds taken; the target is well under a minute on one core (docs/benchmarks.md).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from coff.data.types import Detections
from coff.eval import experiments as ex
from coff.eval import stats

METHODS = ("ego", "late", "early", "fcooper", "coff_noenh", "coff", "coff_trained")
KINDS = ("multilane", "intersection", "parking")


def synthetic_records(n_frames: int, rng: np.random.Generator) -> list:
    """Frames of 12 GT cars; method q finds 3 + q of them (jittered) among 100 detections."""
    records = []
    for i in range(n_frames):
        gt = np.c_[rng.uniform(0, 60, (12, 2)) - [0, 30], np.zeros(12), np.tile([4.2, 1.8, 1.56], (12, 1)),
                   rng.uniform(-3, 3, 12)]
        record = ex.FrameRecord("x", KINDS[i % 3], "", str(i), 1, gt, {})
        for q, method in enumerate(METHODS):
            found = gt[: 3 + q].copy()
            found[:, :2] += rng.normal(0, 0.3, (len(found), 2))
            n = 100 - len(found)
            clutter = np.c_[rng.uniform(0, 60, (n, 2)) - [0, 30], np.zeros(n), np.tile([4.2, 1.8, 1.56], (n, 1)),
                            rng.uniform(-3, 3, n)]
            record.detections[method] = Detections(np.r_[found, clutter], np.r_[rng.uniform(0.4, 1, len(found)),
                                                                                 rng.uniform(0.05, 0.7, n)])
        records.append(record)
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--resamples", type=int, default=1000)
    args = parser.parse_args()
    records = synthetic_records(args.frames, np.random.default_rng(0))
    cfg = dataclasses.replace(ex.EvalConfig(), bootstrap=args.resamples)
    start = time.perf_counter()
    stats.summary_intervals(records, list(METHODS), cfg)
    seconds = time.perf_counter() - start
    print("| measure | value | target |\n|---|---|---|")
    print(f"| summary_intervals, {args.frames} frames x {len(METHODS)} methods x 100 detections, "
          f"B = {args.resamples} | {seconds:.1f} s | < 60 s |")


if __name__ == "__main__":
    main()
