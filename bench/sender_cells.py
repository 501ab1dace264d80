"""Where a sender's cells are lost: each way of reading the cars only a sender sees, warp by warp.

For every frame and every sender alone, the cars that count here are those the receiver has no
point on, that this sender sees (>= 1 point) and whose centre lies inside this sender's own grid:
what its map and its boxes can carry.  Detections of the other cars are ignored (neither true nor
false positives).  Each reading gives AP@0.5 (BEV) on those cars:

    late        the sender's own network (--ego weights) on its own map, boxes moved (late fusion)
    warped      the same map warped into the receiver's grid, read by the same network's RPN and head
    fused RPN   the fused network's (--fused weights) own sender map, warped, read by its RPN and head alone
    fused+rx    the same with the receiver's map: element-wise max (F-Cooper), as the method runs

and each warped reading runs with every warp mode (``bilinear``, ``nearest``, ``splat``: the
receiver cell each sender cell's centre lands in, whole cells, no blending).  Senders are binned by
the heading relative to the receiver: 0-30, 60-120 and 150-180 degrees (and all).

    coff simulate ... --out data/heldout  (or scripts/heldout_data.sh data/heldout)
    .venv/bin/python bench/sender_cells.py --data data/heldout --split test --threads 2
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from coff.data.datasets import open_dataset
from coff.eval import metrics
from coff.fusion.config import FusionConfig
from coff.fusion.late import late_fusion
from coff.fusion.pipeline import decode_heads
from coff.fusion.warp import warp_batch
from coff.geometry.boxes import transform_boxes
from coff.geometry.iou import bev_iou
from coff.geometry.transforms import sender_to_receiver, yaw_of
from coff.model.detector import load_detector

WARPS = ("bilinear", "nearest", "splat")
HEADING_BINS = {"0-30": (0.0, 30.0), "60-120": (60.0, 120.0), "150-180": (150.0, 180.01), "all": (0.0, 180.01)}


@dataclass
class Reading:
    frames: dict[str, list] = field(default_factory=lambda: {b: [] for b in HEADING_BINS})


def sender_only_gt(frame, sender_index: int, grid) -> tuple[np.ndarray, np.ndarray]:
    """(receiver-frame boxes of the cars only this sender can add, receiver-frame boxes of every other car)."""
    gt = frame.gt
    boxes_r = gt.in_sensor_frame(frame.receiver.pose)
    sender = frame.agents[sender_index]
    in_sender_grid = grid.contains(gt.in_sensor_frame(sender.pose)[:, :2])
    receiver_pts = gt.visibility.get(frame.receiver.cav_id, np.zeros(len(boxes_r)))
    sender_pts = gt.visibility.get(sender.cav_id, np.zeros(len(boxes_r)))
    keep = (np.asarray(receiver_pts) == 0) & (np.asarray(sender_pts) > 0) & in_sender_grid & grid.contains(boxes_r[:, :2])
    return boxes_r[keep], boxes_r[~keep]


def frame_eval(boxes: np.ndarray, scores: np.ndarray, gt: np.ndarray, others: np.ndarray) -> metrics.FrameEval:
    """Detections matching a car that does not count here are dropped, as ``gt_subset`` does."""
    if len(others) and len(boxes):
        ignore = (bev_iou(boxes, others) >= 0.5).any(axis=1)
        boxes, scores = boxes[~ignore], scores[~ignore]
    return metrics.FrameEval(boxes, scores, gt)


def heading_bins(T: np.ndarray) -> list[str]:
    heading = abs(np.degrees(yaw_of(T)))
    return [b for b, (lo, hi) in HEADING_BINS.items() if lo <= heading < hi]


def decode(detector, maps, score=0.05):
    return decode_heads(detector, detector.head(maps), FusionConfig(), score)


@torch.no_grad()
def run(args) -> dict[str, Reading]:
    ego, fused = load_detector(args.ego), load_detector(args.fused)
    grid = ego.cfg.grid
    readings: dict[str, Reading] = {}
    add = lambda name, bins, fe: [readings.setdefault(name, Reading()).frames[b].append(fe) for b in bins]
    data = open_dataset(args.data, args.split)
    picks = np.unique(np.linspace(0, len(data) - 1, min(args.frames, len(data))).round().astype(int))
    for i in tqdm(picks, desc="sender cells", unit="frame"):
        frame = data[int(i)]
        receiver = torch.from_numpy(np.ascontiguousarray(frame.receiver.points, dtype=np.float32))
        rx_fused = fused.encode(receiver)
        for k in range(1, len(frame.agents)):
            gt, others = sender_only_gt(frame, k, grid)
            if not len(gt):
                continue
            sender = frame.agents[k]
            T = sender_to_receiver(sender.pose, frame.receiver.pose)
            bins = heading_bins(T)
            points = torch.from_numpy(np.ascontiguousarray(sender.points, dtype=np.float32))
            own = ego.encode(points)[None]
            dets = decode(ego, own)[0]
            moved = late_fusion(type(dets)(np.zeros((0, 7)), np.zeros(0)), [dets], [T], grid)
            add("late (sender's network, boxes moved)", bins, frame_eval(moved.boxes, moved.scores, gt, others))
            sender_fused = fused.over_the_wire(fused.encode(points)[None])
            for warp in WARPS:
                warped, _ = warp_batch(own, [T], grid, warp)
                d = decode(ego, warped)[0]
                add(f"warped, same network ({warp})", bins, frame_eval(d.boxes, d.scores, gt, others))
                warped_f, _ = warp_batch(sender_fused, [T], grid, warp)
                d = decode(fused, warped_f)[0]
                add(f"fused RPN, sender map alone ({warp})", bins, frame_eval(d.boxes, d.scores, gt, others))
                d = decode(fused, torch.maximum(rx_fused[None], warped_f))[0]
                add(f"fused RPN, max with receiver ({warp})", bins, frame_eval(d.boxes, d.scores, gt, others))
    return readings


def table(readings: dict[str, Reading]) -> str:
    lines = ["| reading | " + " | ".join(f"{b}° AP (cars)" for b in HEADING_BINS) + " |",
             "|---|" + "---|" * len(HEADING_BINS)]
    for name, r in readings.items():
        cells = []
        for b in HEADING_BINS:
            frames = r.frames[b]
            if not frames:
                cells.append("–")
                continue
            result = metrics.evaluate(frames, iou_threshold=0.5, score_threshold=0.5)["all"]
            cells.append(f"{100 * result['ap']:.1f} ({result['gt']})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--ego", default="ego", help="the single-vehicle weights late fusion runs")
    p.add_argument("--fused", default="fcooper", help="the fused network (its extractor, RPN and head)")
    p.add_argument("--frames", type=int, default=81, help="frames spread evenly over the split")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    readings = run(args)
    print(f"\nAP@0.5 on the cars only one sender sees, inside its grid (ego={args.ego}, fused={args.fused}, "
          f"{args.data} {args.split}):\n")
    print(table(readings))


if __name__ == "__main__":
    main()
