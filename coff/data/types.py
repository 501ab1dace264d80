"""Typed objects passed between coff's stages."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coff.geometry.boxes import check_boxes, world_to_sensor_boxes
from coff.geometry.camera import CameraView  # a frame's camera, defined with its geometry


@dataclass
class AgentObservation:
    """One connected vehicle at one timestamp: its id, LiDAR pose and points (sensor frame)."""

    cav_id: int
    pose: np.ndarray  # (4, 4) float64 sensor->world
    points: np.ndarray  # (N, 4) float32 x, y, z, intensity in the sensor frame
    speed: float = 0.0  # km/h, as OPV2V's ego_speed
    true_pose: np.ndarray | None = None  # (4, 4) noise-free pose if the file has one

    def __post_init__(self):
        self.pose = np.asarray(self.pose, dtype=np.float64)
        if self.pose.shape != (4, 4):
            raise ValueError(f"AgentObservation {self.cav_id}: pose must be 4x4, got {self.pose.shape}")
        self.points = np.asarray(self.points, dtype=np.float32)
        if self.points.ndim != 2 or self.points.shape[1] != 4:
            raise ValueError(f"AgentObservation {self.cav_id}: points must be (N, 4), got {self.points.shape}")


@dataclass
class GroundTruth:
    """Ground-truth boxes in the world frame, with object ids and per-agent point counts."""

    boxes: np.ndarray  # (N, 7) world frame
    ids: np.ndarray  # (N,) int64 object ids
    visibility: dict[int, np.ndarray] = field(default_factory=dict)  # cav_id -> (N,) points on object
    kinds: list[str] | None = None  # optional class names (car, van, truck)

    def __post_init__(self):
        self.boxes = check_boxes(self.boxes.reshape(-1, 7) if np.size(self.boxes) == 0 else self.boxes)
        self.ids = np.asarray(self.ids, dtype=np.int64)
        if len(self.ids) != len(self.boxes):
            raise ValueError(f"GroundTruth: {len(self.ids)} ids for {len(self.boxes)} boxes")

    def in_sensor_frame(self, T_world_sensor: np.ndarray) -> np.ndarray:
        return world_to_sensor_boxes(self.boxes, T_world_sensor)

    def points_any_agent(self) -> np.ndarray:
        """(N,) the largest number of points any agent got on each object (0 if unknown)."""
        if not self.visibility:
            return np.zeros(len(self.ids), dtype=np.int64)
        return np.max(np.stack(list(self.visibility.values())), axis=0)

    def points_total(self) -> np.ndarray:
        """(N,) points on each object summed over agents."""
        if not self.visibility:
            return np.zeros(len(self.ids), dtype=np.int64)
        return np.sum(np.stack(list(self.visibility.values())), axis=0)


@dataclass
class CoopFrame:
    """All agents of one scenario at one timestamp; ``agents[0]`` is the receiver (ego)."""

    scenario: str
    timestamp: str
    agents: list[AgentObservation]
    gt: GroundTruth
    camera: CameraView | None = None  # the camera bounding the labels (KITTI); None for other datasets

    @property
    def receiver(self) -> AgentObservation:
        return self.agents[0]

    @property
    def senders(self) -> list[AgentObservation]:
        return self.agents[1:]

    def gt_in_receiver_frame(self) -> np.ndarray:
        return self.gt.in_sensor_frame(self.receiver.pose)


@dataclass
class Detections:
    """Boxes with scores in one sensor frame (the receiver's unless said otherwise)."""

    boxes: np.ndarray  # (N, 7)
    scores: np.ndarray  # (N,)

    def __post_init__(self):
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 7)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if len(self.boxes) != len(self.scores):
            raise ValueError(f"Detections: {len(self.scores)} scores for {len(self.boxes)} boxes")

    def __len__(self) -> int:
        return len(self.scores)

    def to_json(self) -> dict:
        # Full float64 precision: rounding creates artificial score ties and moves IoUs, so an
        # evaluation of the written file would not reproduce one computed in memory.
        return {"boxes": self.boxes.tolist(), "scores": self.scores.tolist()}

    @classmethod
    def from_json(cls, record: dict) -> "Detections":
        """Inverse of :meth:`to_json` (exact: JSON floats round-trip float64)."""
        return cls(np.asarray(record["boxes"], dtype=np.float64).reshape(-1, 7),
                   np.asarray(record["scores"], dtype=np.float64))
