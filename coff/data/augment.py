"""Frame-level augmentation applied identically to every agent, so cooperation geometry survives.

Let ``p`` be a point in an agent's sensor frame, ``T`` that agent's sensor->world pose, and apply
the same linear map ``A`` to every agent's points, ``p' = A p``.  Choosing the new poses as below
keeps every sender->receiver relation consistent: a sender point seen in the receiver frame moves
by exactly ``A`` too, ``inv(T_r') T_s' p_s' = A inv(T_r) T_s p_s``.

* rotation about z by theta, ``A = R``: ``T' = T R^-1``, so ``T' p' = T p``: the world (and the
  world GT boxes) is unchanged, while in every sensor frame the scene turns by theta.
* flip y -> -y, ``A = F = diag(1, -1, 1)``: ``T' = F T F`` (still a proper rotation since
  ``det F^2 = 1``), so ``T' p' = F T p``: the world is mirrored too, world boxes get
  ``y -> -y, yaw -> -yaw``.
* scaling by s, ``A = s I``: ``T' = [R | s t]``, so ``T' p' = s T p``: the world scales, world
  boxes scale centre and size.

``augment_frame`` composes flip, then rotation, then scaling; intensity, ids, visibility and kinds
are unchanged.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.conventions import wrap_angle

FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])


def rot_z(theta: float) -> np.ndarray:
    """4x4 rotation about +z by ``theta`` radians."""
    c, s = math.cos(theta), math.sin(theta)
    m = np.identity(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def _linear_points(points: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``A`` (3x3) applied to x, y, z; the other columns (intensity) pass exactly (x 1, + 0).

    One (N, D) @ (D, D) product in the points' dtype: 10x faster than a float64 round trip of the
    xyz slice, which was a tenth of a bf16 training step; float32 keeps 4e-6 m at 50 m.
    """
    M = np.identity(points.shape[1], dtype=points.dtype)
    M[:3, :3] = A
    return points @ M.T


@dataclass(frozen=True)
class _Step:
    """One augmentation: the point map A (3x3), and the matching pose and world-box updates."""

    A: np.ndarray
    pose: Callable[[np.ndarray], np.ndarray]
    boxes: Callable[[np.ndarray], np.ndarray]


def _rotation(theta: float) -> _Step:
    R, R_inv = rot_z(theta), rot_z(-theta)
    return _Step(R[:3, :3], lambda T: T @ R_inv, lambda b: b)


def _flip() -> _Step:
    def flip_boxes(boxes: np.ndarray) -> np.ndarray:
        out = boxes.copy()
        out[:, 1] = -out[:, 1]
        out[:, 6] = wrap_angle(-out[:, 6])
        return out

    return _Step(FLIP_Y[:3, :3], lambda T: FLIP_Y @ T @ FLIP_Y, flip_boxes)


def _scaling(scale: float) -> _Step:
    def scaled_pose(T: np.ndarray) -> np.ndarray:
        out = T.copy()
        out[:3, 3] *= scale
        return out

    def scaled_boxes(boxes: np.ndarray) -> np.ndarray:
        out = boxes.copy()
        out[:, :6] *= scale
        return out

    return _Step(np.identity(3) * scale, scaled_pose, scaled_boxes)


def _apply(frame: CoopFrame, steps: list[_Step]) -> CoopFrame:
    """New frame with ``steps`` applied in order; points are moved once by the composed map."""
    A = np.identity(3)
    for step in steps:
        A = step.A @ A

    def pose_map(T: np.ndarray) -> np.ndarray:
        for step in steps:
            T = step.pose(T)
        return T

    boxes = frame.gt.boxes.copy()
    for step in steps:
        boxes = step.boxes(boxes)
    agents = [
        AgentObservation(
            cav_id=a.cav_id, pose=pose_map(a.pose), points=_linear_points(a.points, A), speed=a.speed,
            true_pose=None if a.true_pose is None else pose_map(a.true_pose))
        for a in frame.agents
    ]
    gt = GroundTruth(boxes=boxes, ids=frame.gt.ids.copy(),
                     visibility={k: v.copy() for k, v in frame.gt.visibility.items()},
                     kinds=None if frame.gt.kinds is None else list(frame.gt.kinds))
    return CoopFrame(scenario=frame.scenario, timestamp=frame.timestamp, agents=agents, gt=gt)


def rotate_frame(frame: CoopFrame, theta: float) -> CoopFrame:
    """Rotate every agent's sensor frame by ``theta`` about z; the world is unchanged."""
    return _apply(frame, [_rotation(theta)])


def flip_frame(frame: CoopFrame) -> CoopFrame:
    """Mirror y -> -y in every sensor frame and in the world."""
    return _apply(frame, [_flip()])


def scale_frame(frame: CoopFrame, scale: float) -> CoopFrame:
    """Scale every sensor frame and the world by ``scale`` (box centres and sizes too)."""
    return _apply(frame, [_scaling(scale)])


def rotate_senders(frame: CoopFrame, rng: np.random.Generator, max_deg: float) -> CoopFrame:
    """Turn each sender's sensor frame by its own uniform angle in [-max_deg, max_deg] about z.

    The world, the GT and the receiver stay as they are (``T' = T R^-1`` per sender), so only the
    frame in which each sender encodes its map changes: under ``align: features`` the receiver then
    warps maps made at every relative heading, not only the scenarios' 0 / 90 / 180 degrees.  What
    falls in the sender's grid changes with the turn, as it would for a sender heading that way.
    """
    def turned(agent: AgentObservation) -> AgentObservation:
        theta = math.radians(float(rng.uniform(-max_deg, max_deg)))
        R, R_inv = rot_z(theta), rot_z(-theta)
        return dataclasses.replace(agent, pose=agent.pose @ R_inv, points=_linear_points(agent.points, R[:3, :3]),
                                   true_pose=None if agent.true_pose is None else agent.true_pose @ R_inv)

    return dataclasses.replace(frame, agents=[frame.receiver] + [turned(a) for a in frame.senders])


def augment_frame(frame: CoopFrame, rng: np.random.Generator, flip_prob: float = 0.5,
                  rot_range: tuple[float, float] = (-math.pi, math.pi),
                  scale_range: tuple[float, float] = (0.95, 1.05)) -> CoopFrame:
    """Random flip, z-rotation and scaling, the same for all agents; returns a new frame.

    The rotation covers the whole ring by default: a 360-degree grid sees a turned scene whole (the
    front crop's +-45 degrees is ``rot_range=(-pi / 4, pi / 4)``).
    """
    steps = [_flip()] if rng.random() < flip_prob else []
    steps += [_rotation(float(rng.uniform(*rot_range))), _scaling(float(rng.uniform(*scale_range)))]
    return _apply(frame, steps)


# ------------------------------------------------------------- realism: what a real sensor adds
#
# Simulated clouds are complete and their intensities clean; real ones lose returns (rain, dark
# paint, beams that miss) and their intensity depends on the sensor's calibration.  These two act
# on each agent's points alone: poses and GT stay as they are (visibility counts are not redone,
# they describe the scene, and min_points filtering keeps working on them).


def _with_points(frame: CoopFrame, points: list[np.ndarray]) -> CoopFrame:
    """A new frame whose agents carry ``points`` (same order); poses, GT and camera are shared."""
    agents = [dataclasses.replace(a, points=p) for a, p in zip(frame.agents, points)]
    return dataclasses.replace(frame, agents=agents)


def drop_points(frame: CoopFrame, rng: np.random.Generator, max_share: float) -> CoopFrame:
    """Each agent loses a share drawn uniformly in [0, max_share] of its points, chosen uniformly."""
    if not 0.0 <= max_share < 1.0:
        raise ValueError(f"drop_points: max_share must be in [0, 1), got {max_share!r}")
    kept = []
    for agent in frame.agents:
        n = len(agent.points)
        n_drop = int(round(float(rng.uniform(0.0, max_share)) * n))
        # a mask, not sorted indices of the kept points: the points keep their order (the ray order of a
        # scan), and choosing the few dropped ones is 50x faster than sorting the many kept ones
        keep = np.ones(n, dtype=bool)
        keep[rng.choice(n, size=n_drop, replace=False)] = False
        kept.append(agent.points[keep])
    return _with_points(frame, kept)


def jitter_intensity(frame: CoopFrame, rng: np.random.Generator, sigma: float) -> CoopFrame:
    """Intensity x a per-agent gain exp(N(0, sigma)) x per-point exp(N(0, sigma/2)), clipped to [0, 1].

    The gain stands for another sensor's calibration, the per-point factor for its noise.
    """
    if not sigma >= 0.0:
        raise ValueError(f"jitter_intensity: sigma must be >= 0, got {sigma!r}")
    jittered = []
    for agent in frame.agents:
        gain = math.exp(float(rng.normal(0.0, sigma)))
        noise = np.exp(rng.normal(0.0, sigma / 2, size=len(agent.points)))
        points = agent.points.copy()
        points[:, 3] = np.clip(points[:, 3] * gain * noise, 0.0, 1.0)
        jittered.append(points)
    return _with_points(frame, jittered)
