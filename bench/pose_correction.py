"""How well the agreement gate's pose fit undoes a localisation error, against the sender's true pose.

For each frame of the split, every agent's own boxes are detected once (``--weights``, default the
``ego_3500`` detector late fusion runs), in its own frame, so that a pose error changes nothing but the
transform.  Then for each Gaussian pose error (sigma of x, y and yaw, as ``coff eval --pose-noise``;
``--seeds`` draws per sender) and each rule, every sender is judged by
:func:`coff.fusion.defence.sender_agreement`:

* ``gate only``: no fit (``correct=False``), the gate as it was before the fit;
* ``fit from 0.3 m``: a fit tried above 0.3 m of claimed offset, kept when it shrinks the offset to 0.7
  of the claimed one, rotation from 3 pairs (the first rule tried);
* ``fit from 0.6 m`` (the default ``PoseFit()``): a fit only for the senders the gate would drop, kept
  when the shared cars then agree to 0.3 m, rotation from 4 pairs.

* ``fit from 0.3 m, residual 0.3 m`` / ``fit from 0 m, residual 0.3 m``: the default's rule, tried from a
  smaller claimed offset (``PoseFit(min_offset_m=...)``).

The pose error of a transform is the mean distance, over probe points spread over the receiver's grid
(every 10 m in x in [-65, 65], y in [-35, 35]), between where it and the true transform put them.
Printed per level and rule: the senders with evidence (>= 3 shared confident cars), refitted and dropped, the median error of the
refitted ones before and after, the share of fits that made the error smaller, and the mean error over
all senders that are fused (dropped ones left out).

    .venv/bin/python bench/pose_correction.py --data data/heldout --split test
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from tqdm import tqdm

from coff.channel.perturb import Perturbation, perturb_frame
from coff.data.datasets import open_dataset
from coff.fusion.config import FusionConfig
from coff.fusion.defence import AGREE_MIN_PAIRS, PoseFit, sender_agreement
from coff.eval.encoding import encode_frame
from coff.geometry.boxes import transform_boxes
from coff.geometry.transforms import sender_to_receiver
from coff.model.detector import load_detector

RULES = {
    "gate only": None,
    "fit from 0.3 m": PoseFit(min_offset_m=0.3, max_residual_m=float("inf"), max_residual_share=0.7, rotate_pairs=3),
    "fit from 0.6 m": PoseFit(),
    "fit from 0.3 m, residual 0.3 m": PoseFit(min_offset_m=0.3),
    "fit from 0 m, residual 0.3 m": PoseFit(min_offset_m=0.0),
}
# every 10 m over the receiver's 360-degree grid
PROBES = np.array([[x, y, 0.0, 1.0] for x in range(-65, 70, 10) for y in range(-35, 40, 10)], dtype=np.float64)


def pose_error_m(T_used: np.ndarray, T_true: np.ndarray) -> float:
    """Mean distance between the probe points as placed by the two transforms (receiver frame)."""
    a, b = PROBES @ T_used.T, PROBES @ T_true.T
    return float(np.mean(np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])))


def judge(rule, dets, frame, noisy) -> list[dict]:
    """One row per sender: claimed and used pose error, and what the gate did."""
    rows = []
    receiver = dets[0]
    for k, sender in enumerate(noisy.senders, start=1):
        claimed = sender_to_receiver(sender.pose, noisy.receiver.pose)
        true = sender_to_receiver(frame.agents[k].pose, frame.receiver.pose)
        boxes = transform_boxes(dets[k].boxes, claimed)
        found = sender_agreement(receiver.boxes, receiver.scores, boxes, dets[k].scores, correct=rule is not None,
                                 fit=rule or PoseFit())
        used = claimed if found.correction is None else found.correction @ claimed
        rows.append({"before": pose_error_m(claimed, true), "after": pose_error_m(used, true),
                     "fitted": found.correction is not None, "dropped": found.disagrees,
                     "evidence": found.shared >= AGREE_MIN_PAIRS})
    return rows


def table(results: dict) -> str:
    lines = ["| pose error (sigma) | rule | senders | with >= 3 shared cars | refitted | dropped | refitted: error before "
             "→ after (median, m) | fits that helped | mean error of the fused senders (m) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for level, by_rule in results.items():
        for name, rows in by_rule.items():
            fitted = [r for r in rows if r["fitted"]]
            fused = [r["after"] for r in rows if not r["dropped"]]
            change = (f"{np.median([r['before'] for r in fitted]):.2f} → {np.median([r['after'] for r in fitted]):.2f}"
                      if fitted else "–")
            helped = f"{np.mean([r['after'] < r['before'] for r in fitted]):.0%}" if fitted else "–"
            lines.append(f"| {level} | {name} | {len(rows)} | {np.mean([r['evidence'] for r in rows]):.0%} | "
                         f"{len(fitted) / len(rows):.1%} | "
                         f"{np.mean([r['dropped'] for r in rows]):.1%} | {change} | {helped} | "
                         f"{np.mean(fused) if fused else float('nan'):.2f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--weights", default="ego")
    parser.add_argument("--levels", default="0,0.2,0.4,0.6", help="pose-noise sigmas (m and deg alike)")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--max-frames", type=int)
    args = parser.parse_args()
    torch.set_num_threads(1)
    detector = load_detector(args.weights).eval()
    dataset = open_dataset(args.data, args.split)
    n = len(dataset) if args.max_frames is None else min(args.max_frames, len(dataset))
    levels = [float(v) for v in args.levels.split(",")]
    results = {f"{s:g} m / {s:g} deg": {name: [] for name in RULES} for s in levels}
    for i in tqdm(range(n), desc="frames", unit="frame"):
        frame = dataset[i]
        if len(frame.agents) < 2:
            continue
        # each agent's own boxes in its own frame, as the eval's gate gets them
        dets = encode_frame(detector, frame, range(1, len(frame.agents)), FusionConfig()).agents_detected(0.1)
        for s, level in zip(levels, results):
            for seed in range(args.seeds if s > 0 else 1):
                noisy = perturb_frame(frame, Perturbation(pose_noise=(s, s), seed=seed))
                for name, rule in RULES.items():
                    results[level][name] += judge(rule, dets, frame, noisy)
    print(f"{args.data} {args.split}: {n} frames, weights {args.weights}, {args.seeds} draws per sender and level")
    print(table(results))


if __name__ == "__main__":
    main()
