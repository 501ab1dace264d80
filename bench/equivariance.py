"""Rotation self-consistency of the shared BEV map: is warping a turned map the same as turning boxes?

For each simulated receiver cloud (hdl64, one scene each, cycling multilane / intersection /
parking) and each angle theta in {0, 30, 90, 180} degrees, the cloud is expressed in a frame
turned by theta about a pivot, encoded there, and brought back to the original frame two ways:

* **warped map back** (what feature-level fusion does): ``warp_to_receiver`` with the
  turned->original transform, then head + decode on the warped map;
* **boxes rotated back** (what late fusion does): head + decode on the turned map, then the boxes
  moved with the same transform.

Pivots (``--pivot``): ``centre`` = the grid centre (35.2, 0) (default), ``origin`` = the sensor
(0, 0).  Both are corners of the 0.4 m pillar grid and of the 0.8 m map grid, so a multiple of 90
degrees maps pillars onto pillars (exactly about the origin; about the centre up to points within
float rounding of a pillar edge) and map cells onto map cells (the warp is an exact copy).  About
the centre the sensor moves (to (70.4, 0), looking backwards, at 180 degrees); about the origin it
stays put, but a half turn leaves no region both grids see.  A last row, ``0, shift +8 m``, is a
control: a pure translation by 10 whole map cells, no turn.

Compared region: box centres within ``--radius`` (30 m) of the pivot and 2 m inside the grid in
both frames (about the centre that is just the 30 m disc, its own image under any turn).  A
reference box (unturned, score >= 0.5, in the region) is *matched* when a box of the path (any
decoded score >= 0.05) has BEV IoU >= 0.5 with it (greedy one-to-one, by descending score:
``coff.eval.metrics.match_frame``).  Errors are means over matched pairs; |yaw error| is modulo
180 degrees.  AP@0.5 is against the counted GT (``coff.eval.experiments.counted_gt``) in the
region, with the detections in the region, every frame sorted together.

    .venv/bin/python bench/equivariance.py --weights default --frames 6 --mode bilinear
    .venv/bin/python bench/equivariance.py --weights default --frames 6 --mode bilinear --pivot origin
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np
import torch

from coff.data.types import Detections
from coff.eval.experiments import KINDS, EvalConfig, counted_gt
from coff.eval.metrics import FrameEval, box_agreement, evaluate
from coff.fusion.warp import warp_to_receiver
from coff.geometry.boxes import transform_boxes
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import invert, transform_points
from coff.model.detector import load_detector
from coff.sim.simulate import SimConfig, simulate_scenario

ANGLES_DEG = (0.0, 30.0, 90.0, 180.0)
PIVOTS = {"centre": (35.2, 0.0), "origin": (0.0, 0.0)}  # both are pillar (0.4 m) and map-cell (0.8 m) corners
PIVOT = PIVOTS["centre"]
RADIUS_M = 30.0
MARGIN_M = 2.0  # a compared box's centre stays this far inside the grid in both frames
REF_SCORE = 0.5
IOU = 0.5
DECODE_SCORE = 0.05  # everything the variants can match / AP runs over
SEED = 2024
SHIFT_M = 8.0  # control: 10 whole map cells along x, no turn


def turn_about(theta_deg: float, pivot=PIVOT) -> np.ndarray:
    """4x4 rotation by ``theta_deg`` about z through ``pivot``: the turned->original transform.

    Multiples of 90 degrees get exact 0 / +-1 entries (no 1e-17 leftovers of cos(pi / 2)).
    """
    theta = math.radians(theta_deg)
    c, s = math.cos(theta), math.sin(theta)
    if float(theta_deg) % 90.0 == 0.0:
        c, s = float(round(c)), float(round(s))
    T = np.identity(4)
    T[:2, :2] = [[c, -s], [s, c]]
    p = np.asarray(pivot, dtype=np.float64)
    T[:2, 3] = p - T[:2, :2] @ p
    return T


def _inside(xy: np.ndarray, grid: BEVGrid, margin: float) -> np.ndarray:
    return ((xy[:, 0] >= grid.x_range[0] + margin) & (xy[:, 0] < grid.x_range[1] - margin)
            & (xy[:, 1] >= grid.y_range[0] + margin) & (xy[:, 1] < grid.y_range[1] - margin))


def in_region(boxes: np.ndarray, T: np.ndarray, grid: BEVGrid, pivot=PIVOT, radius: float = RADIUS_M,
              margin: float = MARGIN_M) -> np.ndarray:
    """Original-frame boxes whose centre is in the disc around ``pivot`` and inside the grid
    (``margin`` m in) both in the original frame and in the turned frame (``T``: turned->original).

    About the grid centre the 30 m disc is its own image and lies inside the grid, so this is just
    the disc; about the origin it is the part of the disc that both grids see.
    """
    xy = boxes[:, :2]
    turned = (xy - T[:2, 3]) @ T[:2, :2]  # R^T (p - t), row-wise
    in_disc = np.hypot(xy[:, 0] - pivot[0], xy[:, 1] - pivot[1]) <= radius
    return in_disc & _inside(xy, grid, margin) & _inside(turned, grid, margin)


def sample_clouds(n: int, seed: int = SEED, lidar: str = "hdl64"):
    """``n`` receiver clouds, one per scene, cycling multilane / intersection / parking."""
    for k in range(n):
        cfg = SimConfig(scenario=KINDS[k % len(KINDS)], lidar=lidar, n_senders=0, n_frames=1, seed=seed,
                        index=k, split="test")
        yield next(iter(simulate_scenario(cfg)))


def decode(detector, fmap: torch.Tensor) -> Detections:
    with torch.no_grad():
        return detector.decode(detector.head(fmap[None]), score_threshold=DECODE_SCORE)[0]


def encode(detector, points: np.ndarray) -> torch.Tensor:
    with torch.no_grad():
        return detector.encode(torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)))


def turned_variants(detector, points: np.ndarray, T: np.ndarray, mode: str) -> tuple[Detections, Detections]:
    """(warped-map detections, boxes-rotated-back detections), both in the original frame.

    ``T`` is the turned->original transform (:func:`turn_about`); the cloud is encoded in the
    turned frame, ``inv(T) p``.
    """
    fmap = encode(detector, transform_points(points, invert(T)))
    warped, _ = warp_to_receiver(fmap, T, detector.cfg.grid, mode=mode)
    via_map = decode(detector, warped)
    turned = decode(detector, fmap)
    via_boxes = Detections(transform_boxes(turned.boxes, T), turned.scores)
    return via_map, via_boxes


def compare(ref: Detections, cand: Detections, region: np.ndarray) -> dict:
    """Match reference boxes (score >= REF_SCORE, ``region`` mask over ``ref``) with candidate boxes."""
    a = box_agreement(ref, cand, region, REF_SCORE, IOU)
    return {"ref": a.ref, "matched": a.matched, "centre": a.centre_m.tolist(), "yaw": a.yaw_deg.tolist(),
            "score": a.score.tolist()}


def _mean(values) -> str:
    return f"{np.mean(values):.3f}" if len(values) else "—"


def _ap(frames: list[FrameEval]) -> str:
    if not any(len(f.gt_boxes) for f in frames):
        return "—"
    return f"{evaluate(frames, iou_threshold=IOU)['all']['ap']:.4f}"


def shift_x(metres: float) -> np.ndarray:
    """Turned->original transform of a pure translation: the cloud encoded ``metres`` further along +x."""
    T = np.identity(4)
    T[0, 3] = -float(metres)
    return T


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default="ego")
    parser.add_argument("--frames", type=int, default=6, help="receiver clouds (one scene each)")
    parser.add_argument("--mode", choices=("bilinear", "nearest"), default="bilinear")
    parser.add_argument("--pivot", choices=tuple(PIVOTS), default="centre",
                        help="turn about the grid centre (35.2, 0) or the sensor origin (0, 0)")
    parser.add_argument("--radius", type=float, default=RADIUS_M, help="compare boxes within this of the pivot")
    parser.add_argument("--shift", type=float, default=SHIFT_M,
                        help="control row: a pure +x translation by this many metres (0: no control row)")
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    detector = load_detector(args.weights)
    grid, eval_cfg, pivot = detector.cfg.grid, EvalConfig(), PIVOTS[args.pivot]
    cases = {f"{a:g}": turn_about(a, pivot) for a in ANGLES_DEG}
    if args.shift:
        cases[f"0, shift {args.shift:+g} m"] = shift_x(args.shift)

    stats = {(path, c): [] for path in ("map", "boxes") for c in cases}
    ap_frames = {(path, c): [] for path in ("unturned", "map", "boxes") for c in cases}
    n_points = []
    for frame in sample_clouds(args.frames, args.seed):
        points = frame.receiver.points
        n_points.append(len(points))
        gt, _ = counted_gt(frame, grid, eval_cfg)
        ref = decode(detector, encode(detector, points))
        for c, T in cases.items():
            region = lambda boxes: in_region(boxes, T, grid, pivot, args.radius)
            gt_in = gt[region(gt)] if len(gt) else gt
            via_map, via_boxes = turned_variants(detector, points, T, args.mode)
            for path, det in (("unturned", ref), ("map", via_map), ("boxes", via_boxes)):
                keep = region(det.boxes)
                ap_frames[(path, c)].append(FrameEval(det.boxes[keep], det.scores[keep], gt_in))
                if path != "unturned":
                    stats[(path, c)].append(compare(ref, det, region(ref.boxes)))

    print(f"{args.frames} hdl64 receiver clouds (seed {args.seed}, mean {np.mean(n_points):.0f} points), "
          f"weights {args.weights!r}, warp mode {args.mode!r}; turned about {pivot}, compared within "
          f"{args.radius:g} m of it and {MARGIN_M:g} m inside the grid in both frames; reference = unturned "
          f"boxes with score >= {REF_SCORE}; matched = BEV IoU >= {IOU} with a decoded box (score >= {DECODE_SCORE})")
    titles = {"map": "warped map back (feature-level fusion path)",
              "boxes": "boxes rotated back (late-fusion path)"}
    for path in ("map", "boxes"):
        print(f"\n{titles[path]}\n")
        print("| θ (deg) | matched / unturned boxes | match % | mean centre error (m) "
              "| mean abs yaw error (deg, mod 180) | mean abs score diff |")
        print("|---|---|---|---|---|---|")
        for c in cases:
            rows = stats[(path, c)]
            ref_n, hit_n = sum(r["ref"] for r in rows), sum(r["matched"] for r in rows)
            cat = {k: [v for r in rows for v in r[k]] for k in ("centre", "yaw", "score")}
            pct = f"{100.0 * hit_n / ref_n:.1f}" if ref_n else "—"
            print(f"| {c} | {hit_n} / {ref_n} | {pct} | {_mean(cat['centre'])} | {_mean(cat['yaw'])} "
                  f"| {_mean(cat['score'])} |")
    print("\nAP@0.5 (BEV, all scores >= 0.05, frames sorted together) against the counted GT in the region\n")
    print("| θ (deg) | GT boxes | unturned | warped map back | boxes rotated back |")
    print("|---|---|---|---|---|")
    for c in cases:
        gt_n = sum(len(f.gt_boxes) for f in ap_frames[("unturned", c)])
        print(f"| {c} | {gt_n} | " + " | ".join(_ap(ap_frames[(p, c)]) for p in ("unturned", "map", "boxes")) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
