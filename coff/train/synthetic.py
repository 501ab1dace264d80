"""Toy cooperative frames (box shells + ground, no occlusion) for tests, benchmarks, smoke runs.

Not a simulator (coff.sim is): it only makes frames whose GT is unambiguous in a few lines.
"""
from __future__ import annotations

import numpy as np

from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.boxes import box_corners, points_in_boxes
from coff.geometry.transforms import invert, transform_points

MOUNT_HEIGHT = 1.8  # LiDAR above the ground: the ground is at z = -1.8 in every sensor frame


def agent_pose(x: float, y: float, yaw: float) -> np.ndarray:
    """4x4 sensor->world pose of a LiDAR at ground position (x, y) with a heading."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.identity(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, 0.0)
    return T


def car_box(x: float, y: float, yaw: float, l: float = 4.2, w: float = 1.8, h: float = 1.6) -> np.ndarray:
    """World box of a car standing on the ground (z = -MOUNT_HEIGHT)."""
    return np.array([x, y, -MOUNT_HEIGHT + h / 2, l, w, h, yaw])


def _shell_points(box: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly on the sides and top of a box (world frame), (n, 3)."""
    l, w, h = box[3:6]
    u = rng.uniform(-0.5, 0.5, size=(n, 3)) * (l, w, h)
    face = rng.integers(0, 5, size=n)  # 0/1: +-x side, 2/3: +-y side, 4: top
    u[face == 0, 0], u[face == 1, 0] = l / 2, -l / 2
    u[face == 2, 1], u[face == 3, 1] = w / 2, -w / 2
    u[face == 4, 2] = h / 2
    c, s = np.cos(box[6]), np.sin(box[6])
    return np.stack([u[:, 0] * c - u[:, 1] * s + box[0], u[:, 0] * s + u[:, 1] * c + box[1], u[:, 2] + box[2]], 1)


def synthetic_frame(boxes: np.ndarray, poses: list[np.ndarray], rng: np.random.Generator,
                    points_per_box: int = 300, ground_points: int = 3000, ground_radius: float = 40.0,
                    scenario: str = "synthetic", timestamp: str = "000000") -> CoopFrame:
    """Every agent sees every box (within ``ground_radius``) plus a ground disc around itself."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    world_cars = np.concatenate([_shell_points(b, points_per_box, rng) for b in boxes]) if len(boxes) else np.zeros((0, 3))
    agents, visibility = [], {}
    for cav_id, pose in enumerate(poses):
        r = ground_radius * np.sqrt(rng.uniform(size=ground_points))
        a = rng.uniform(0, 2 * np.pi, size=ground_points)
        ground = np.stack([r * np.cos(a), r * np.sin(a), np.full(ground_points, -MOUNT_HEIGHT)], 1)
        cars = transform_points(world_cars, invert(pose))
        cars = cars[np.linalg.norm(cars[:, :2], axis=1) < ground_radius]
        xyz = np.concatenate([ground, cars]) + rng.normal(0, 0.01, size=(len(ground) + len(cars), 3))
        intensity = np.concatenate([np.full(len(ground), 0.1), np.full(len(cars), 0.6)])[:, None]
        points = np.concatenate([xyz, intensity], 1).astype(np.float32)
        agents.append(AgentObservation(cav_id, pose, points))
        world_points = transform_points(points[:, :3].astype(np.float64), pose)
        visibility[cav_id] = points_in_boxes(world_points, boxes, margin=0.05).sum(axis=1).astype(np.int64)
    gt = GroundTruth(boxes, np.arange(len(boxes)) + 100, visibility)
    return CoopFrame(scenario, timestamp, agents, gt)


def synthetic_frames(n: int, seed: int = 0, n_cars: int = 4, x_range=(4.0, 22.0), y_range=(-9.0, 9.0),
                     sender_offset=(12.0, 0.0), **kwargs) -> list[CoopFrame]:
    """n two-agent frames with random non-overlapping cars in the receiver's front area."""
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        boxes: list[np.ndarray] = []
        while len(boxes) < n_cars:
            cand = car_box(rng.uniform(*x_range), rng.uniform(*y_range), rng.uniform(-np.pi, np.pi))
            corners = box_corners(cand[None])[0]
            if all(np.linalg.norm(cand[:2] - b[:2]) > 5.0 for b in boxes) and np.all(np.abs(corners[:, 1]) < 12.8):
                boxes.append(cand)
        poses = [agent_pose(0, 0, 0), agent_pose(*sender_offset, rng.uniform(-np.pi, np.pi))]
        frames.append(synthetic_frame(np.stack(boxes), poses, rng, timestamp=f"{k:06d}", **kwargs))
    return frames


def tiny_model_config(**overrides):
    """A 25.6 m x 25.6 m grid with narrow layers: trains in milliseconds per step (tests)."""
    from coff.geometry.grid import BEVGrid
    from coff.model.config import ModelConfig

    values = dict(grid=BEVGrid((0.0, 25.6), (-12.8, 12.8), (-3.0, 1.0), 0.4, 2), pfn_channels=16,
                  block1_channels=32, block1_layers=1, block2_channels=64, block2_layers=1,
                  up_channels=32, channels=64)
    values.update(overrides)
    return ModelConfig(**values)
