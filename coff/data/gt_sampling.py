"""Ground-truth sampling (SECOND's copy-paste): cars cut from some scenes and pasted into others.

A simulated training set has few cars per frame and the same few layouts; pasting more cars makes
every frame show more positives in more places.  As in SECOND, an object is pasted back at the
place it was cut from in its receiver's frame (not moved or turned): its viewpoint, point density
and self-occlusion then stay those a receiver LiDAR really produces at that place.

Only the receiver sees a pasted car: the senders' clouds are left alone, and the new GT box has
0 points for every other agent.  Points are cut from and pasted into the receiver's cloud within
the box grown by ``CUT_MARGIN_M`` in length and width, so a car's edge returns come along and no
remnant of an occupant stays inside a pasted car.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from coff.data.types import CoopFrame, GroundTruth
from coff.geometry.boxes import points_in_boxes, transform_boxes
from coff.geometry.iou import bev_intersection_area
from coff.geometry.transforms import invert

CUT_MARGIN_M = 0.2  # grown in l and w (0.1 m each side) when cutting and clearing points
CLEARANCE_M = 0.5  # a pasted box keeps this distance (BEV) from every other box
DEFAULT_KIND = "car"  # the kind of an object cut from a frame without kinds


@dataclass(frozen=True)
class SampledObject:
    """One object of the bank: its points in its box's own frame and where its box was."""

    points: np.ndarray  # (K, 4) float32 x, y, z, intensity in the box frame (centre origin, x along l)
    size: np.ndarray  # (3,) l, w, h
    pose: np.ndarray  # (4,) x, y, z, yaw of the box in the receiver frame it came from
    kind: str
    source: str  # "scenario/timestamp" it was cut from, for debugging

    def box(self) -> np.ndarray:
        """(7,) the receiver-frame box at its original place."""
        x, y, z, yaw = self.pose
        return np.array([x, y, z, *self.size, yaw])

    def receiver_points(self) -> np.ndarray:
        """(K, 4) float32 points back at the original place, in the receiver frame."""
        return _from_box_frame(self.points, self.box())


@dataclass
class ObjectBank:
    """The objects GT sampling draws from (see the module docstring)."""

    objects: list[SampledObject]

    def __len__(self) -> int:
        return len(self.objects)

    @classmethod
    def from_frames(cls, frames: Sequence[CoopFrame], min_points: int = 20, max_objects: int = 2000) -> "ObjectBank":
        """Cut every GT object with >= min_points receiver points, in frame order, up to max_objects."""
        objects: list[SampledObject] = []
        for frame in frames:
            objects += _cut_objects(frame, min_points)
            if len(objects) >= max_objects:
                break
        return cls(objects[:max_objects])


def _cut_region(boxes: np.ndarray) -> np.ndarray:
    grown = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    grown[:, 3:5] += CUT_MARGIN_M
    return grown


def _to_box_frame(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    out = points.copy()
    d = points[:, :3].astype(np.float64) - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    out[:, 0] = d[:, 0] * c + d[:, 1] * s
    out[:, 1] = -d[:, 0] * s + d[:, 1] * c
    out[:, 2] = d[:, 2]
    return out


def _from_box_frame(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    out = points.copy()
    local = points[:, :3].astype(np.float64)
    c, s = np.cos(box[6]), np.sin(box[6])
    out[:, 0] = local[:, 0] * c - local[:, 1] * s + box[0]
    out[:, 1] = local[:, 0] * s + local[:, 1] * c + box[1]
    out[:, 2] = local[:, 2] + box[2]
    return out


def _cut_objects(frame: CoopFrame, min_points: int) -> list[SampledObject]:
    boxes = frame.gt_in_receiver_frame()
    points = frame.receiver.points
    inside = points_in_boxes(points, _cut_region(boxes))
    kinds = frame.gt.kinds or [DEFAULT_KIND] * len(boxes)
    source = f"{frame.scenario}/{frame.timestamp}"
    return [SampledObject(_to_box_frame(points[mask], box), box[3:6].copy(), box[[0, 1, 2, 6]].copy(),
                          str(kind), source)
            for box, mask, kind in zip(boxes, inside, kinds) if mask.sum() >= min_points]


def _is_clear(candidate: np.ndarray, occupied: np.ndarray, agent_xy: np.ndarray) -> bool:
    """True if the candidate's footprint, grown by CLEARANCE_M each side, touches no occupied box
    and covers no agent's LiDAR (an object cut near where this frame's receiver or a sender stands)."""
    grown = candidate.copy()
    grown[3:5] += 2 * CLEARANCE_M
    if len(occupied) and bev_intersection_area(grown[None], occupied).max() > 0:
        return False
    return not points_in_boxes(np.c_[agent_xy, np.full(len(agent_xy), candidate[2])], grown[None]).any()


def paste_objects(frame: CoopFrame, rng: np.random.Generator, bank: ObjectBank, count: int) -> CoopFrame:
    """Up to ``count`` bank objects pasted into the receiver's cloud at their original places.

    Draws ``count`` distinct objects; one whose BEV box would come within CLEARANCE_M of a GT box
    or an object pasted before it is skipped (so fewer may be pasted).  Returns a new frame.
    """
    if count <= 0 or len(bank) == 0:
        return frame
    receiver = frame.receiver
    occupied = frame.gt_in_receiver_frame()
    to_receiver = invert(receiver.pose)
    agent_xy = np.array([(to_receiver @ a.pose)[:2, 3] for a in frame.agents])
    chosen: list[SampledObject] = []
    for k in rng.choice(len(bank), size=min(count, len(bank)), replace=False):
        obj = bank.objects[int(k)]
        if _is_clear(obj.box(), occupied, agent_xy):
            chosen.append(obj)
            occupied = np.concatenate([occupied, obj.box()[None]])
    if not chosen:
        return frame
    return _with_pasted(frame, chosen)


def _in_any(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P,) points inside any box; only points within a box's reach are tested exactly (3x faster on 100k)."""
    reach = np.hypot(boxes[:, 3], boxes[:, 4]) / 2
    near = np.zeros(len(points), dtype=bool)
    for box, r in zip(boxes, reach):
        near |= (np.abs(points[:, 0] - box[0]) <= r) & (np.abs(points[:, 1] - box[1]) <= r)
    inside = np.zeros(len(points), dtype=bool)
    inside[near] = points_in_boxes(points[near], boxes).any(axis=0)
    return inside


def _with_pasted(frame: CoopFrame, chosen: list[SampledObject]) -> CoopFrame:
    """The frame with ``chosen`` (already checked for overlaps) in the receiver's cloud and GT."""
    receiver = frame.receiver
    boxes = np.stack([obj.box() for obj in chosen])
    background = receiver.points[~_in_any(receiver.points, _cut_region(boxes))]
    pasted = [obj.receiver_points() for obj in chosen]
    points = np.concatenate([background, *pasted]).astype(np.float32)
    seen = np.array([points_in_boxes(p, box[None]).sum() for p, box in zip(pasted, boxes)], dtype=np.int64)
    agents = [dataclasses.replace(receiver, points=points)] + frame.senders
    return dataclasses.replace(frame, agents=agents, gt=_with_boxes(frame, boxes, seen, [o.kind for o in chosen]))


def _with_boxes(frame: CoopFrame, receiver_boxes: np.ndarray, seen: np.ndarray, kinds: list[str]) -> GroundTruth:
    """GT with the pasted boxes appended (world frame, fresh ids); only the receiver saw them."""
    gt, n = frame.gt, len(receiver_boxes)
    start = int(gt.ids.max()) + 1 if len(gt.ids) else 0
    visibility = {cav: np.concatenate([v, seen if cav == frame.receiver.cav_id else np.zeros(n, dtype=v.dtype)])
                  for cav, v in gt.visibility.items()}
    # a frame without kinds keeps none: the kinds of its own boxes are unknown
    new_kinds = None if gt.kinds is None else list(gt.kinds) + kinds
    return GroundTruth(boxes=np.concatenate([gt.boxes, transform_boxes(receiver_boxes, frame.receiver.pose)]),
                       ids=np.concatenate([gt.ids, np.arange(start, start + n, dtype=np.int64)]),
                       visibility=visibility, kinds=new_kinds)
