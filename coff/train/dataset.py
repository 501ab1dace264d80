"""Training frames: any sequence of CoopFrames (e.g. OPV2VDataset) + deterministic augmentation.

Item keys are ``(index, epoch)`` so that a frame's augmentation depends only on
(seed, epoch, index): a resumed run, or a DDP rank, sees exactly the frames a straight run would.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from coff.data.gt_sampling import ObjectBank, paste_objects
from coff.data.types import CoopFrame
from coff.geometry.camera import points_in_fov
from coff.geometry.grid import BEVGrid


@dataclass(frozen=True)
class Realism:
    """The augmentations beyond flip / rotate / scale (0: off; TrainConfig's fields): those that make
    simulated frames look like real ones, and the senders' own turn."""

    point_drop: float = 0.0  # each agent loses a share in [0, point_drop] of its points
    intensity_jitter: float = 0.0  # sigma of the log intensity gain
    gt_sampling: int = 0  # bank objects pasted per frame
    gt_bank_frames: int = 200  # training frames, evenly spaced, the bank is cut from
    sender_rotation_deg: float = 0.0  # each sender's frame turns by up to this (coff.data.augment.rotate_senders)
    rotation_deg: float = 180.0  # the whole scene turns by up to this for every agent (180: the whole ring)

    @classmethod
    def of(cls, train_cfg) -> "Realism":
        return cls(train_cfg.point_drop, train_cfg.intensity_jitter, train_cfg.gt_sampling, train_cfg.gt_bank_frames,
                   train_cfg.sender_rotation_deg, train_cfg.rotation_deg)


class TrainFrames(torch.utils.data.Dataset):
    """Wraps a frame sequence; ``dataset[(i, epoch)]`` is frame i, augmented if enabled.

    Augmentation order: GT sampling, flip/rotate/scale, sender turn, point drop, intensity jitter, all drawn
    from one rng seeded by (seed, epoch, index).  An augmentation left at 0 draws nothing, so the
    frames of a run without it are those of coff before it existed.
    """

    def __init__(self, frames: Sequence[CoopFrame], seed: int = 0, augment: bool = True,
                 realism: Realism = Realism(), bank: ObjectBank | None = None):
        self.frames = frames
        self.seed = int(seed)
        self.augment = augment
        self.realism = realism
        self._bank = bank
        self._augment = _import_augment() if augment else None

    def __len__(self) -> int:
        return len(self.frames)

    def object_bank(self) -> ObjectBank:
        """The GT-sampling bank, cut once from evenly spaced training frames (camera-cropped).

        Call it before DataLoader workers fork, so that they share it instead of each cutting its own.
        """
        if self._bank is None:
            n = len(self.frames)
            picks = np.unique(np.linspace(0, n - 1, min(n, self.realism.gt_bank_frames)).round().astype(int))
            self._bank = ObjectBank.from_frames([camera_cropped(self.frames[int(i)]) for i in picks])
        return self._bank

    def __getitem__(self, key) -> CoopFrame:
        index, epoch = key if isinstance(key, tuple) else (key, 0)
        frame = camera_cropped(self.frames[index])
        if self._augment is not None:
            rng = np.random.default_rng([self.seed, int(epoch), int(index)])
            frame = self._augmented(frame, rng)
        return frame

    def _augmented(self, frame: CoopFrame, rng: np.random.Generator) -> CoopFrame:
        real, aug = self.realism, self._augment
        if real.gt_sampling > 0:
            frame = paste_objects(frame, rng, self.object_bank(), real.gt_sampling)
        turn = math.radians(real.rotation_deg)
        frame = aug.augment_frame(frame, rng, rot_range=(-turn, turn))
        if real.sender_rotation_deg > 0:
            frame = aug.rotate_senders(frame, rng, real.sender_rotation_deg)
        if real.point_drop > 0:
            frame = aug.drop_points(frame, rng, real.point_drop)
        if real.intensity_jitter > 0:
            frame = aug.jitter_intensity(frame, rng, real.intensity_jitter)
        return frame


def camera_cropped(frame: CoopFrame) -> CoopFrame:
    """A camera-labelled frame (KITTI) keeps only the receiver's points in the image.

    Its labels cover the camera's view alone: the cars outside it would teach the detector that
    cars are background (SECOND and PointPillars crop KITTI the same way).
    """
    if frame.camera is None:
        return frame
    receiver = frame.receiver
    kept = receiver.points[points_in_fov(receiver.points, frame.camera)]
    agents = [dataclasses.replace(receiver, points=kept)] + frame.senders
    return dataclasses.replace(frame, agents=agents)


def _import_augment():
    """The coff.data.augment module, or None (with a warning) where it is not available."""
    try:
        from coff.data import augment
    except ModuleNotFoundError:
        warnings.warn("coff.data.augment is not available: training without augmentation")
        return None
    return augment


def collate_frames(batch: list[CoopFrame]) -> list[CoopFrame]:
    """Frames stay typed objects; fusion and the loss consume them one by one."""
    return list(batch)


def training_boxes(frame: CoopFrame, grid: BEVGrid, fusion: str, min_points: int = 1) -> np.ndarray:
    """(M, 7) receiver-frame GT boxes ``fusion`` learns: ego only the cars its own cloud sees.

    A car nobody in view of the receiver cannot be learnt from its cloud alone; cooperative methods
    count the points of any agent (:func:`seen_boxes`).
    """
    return seen_boxes(frame, grid, min_points, receiver_only=fusion == "ego")


def sender_only_weights(frame: CoopFrame, grid: BEVGrid, fusion: str, min_points: int, weight: float) -> np.ndarray:
    """(M,) float32 loss weights of :func:`training_boxes`' boxes: ``weight`` for a car only a sender sees.

    Only a cooperative method can learn such a car, so ego's boxes (its own cloud's) all weigh 1, as do
    the boxes of frames without visibility information.
    """
    boxes = frame.gt_in_receiver_frame()
    keep = _counted(frame, boxes, grid, min_points, receiver_only=fusion == "ego")
    visibility = frame.gt.visibility
    weights = np.ones(int(keep.sum()), dtype=np.float32)
    if fusion == "ego" or weight == 1.0 or not visibility or min_points <= 0:
        return weights
    own = np.asarray(visibility.get(frame.receiver.cav_id, np.zeros(len(boxes), dtype=np.int64)))[keep]
    weights[own == 0] = weight  # counted, so some sender has >= min_points on it
    return weights


def seen_boxes(frame: CoopFrame, grid: BEVGrid, min_points: int = 1, receiver_only: bool = False) -> np.ndarray:
    """(M, 7) float32 receiver-frame GT boxes with the centre inside the grid and >= ``min_points`` points
    in any agent's cloud (``receiver_only``: in the receiver's).  Frames without visibility
    information keep every box inside the grid.
    """
    boxes = frame.gt_in_receiver_frame()
    return boxes[_counted(frame, boxes, grid, min_points, receiver_only)].astype(np.float32)


def _counted(frame: CoopFrame, boxes: np.ndarray, grid: BEVGrid, min_points: int, receiver_only: bool) -> np.ndarray:
    """(M,) bool: the receiver-frame boxes :func:`seen_boxes` keeps."""
    keep = grid.contains(boxes[:, :2]) if len(boxes) else np.zeros(0, dtype=bool)
    visibility = frame.gt.visibility
    if visibility and min_points > 0:
        if receiver_only:
            seen = visibility.get(frame.receiver.cav_id, np.zeros(len(boxes), dtype=np.int64))
        else:
            ids = [a.cav_id for a in frame.agents if a.cav_id in visibility]
            seen = np.max(np.stack([visibility[i] for i in ids]), axis=0) if ids else np.zeros(len(boxes))
        keep &= np.asarray(seen) >= min_points
    return keep


def epoch_batches(num_frames: int, batch_size: int, seed: int, epoch: int,
                  rank: int = 0, world_size: int = 1) -> list[list[tuple[int, int]]]:
    """This rank's batches of one epoch: a seeded permutation, sharded round-robin by rank.

    Every rank gets the same number of batches (the permutation is cut to a multiple of
    world_size * batch_size, at least one batch), so DDP's collective calls always pair up.
    """
    order = torch.randperm(num_frames, generator=torch.Generator().manual_seed(seed * 100_003 + epoch)).tolist()
    per_step = world_size * batch_size
    steps = max(1, num_frames // per_step)
    if len(order) < steps * per_step:  # tiny datasets: repeat the permutation to fill one step
        order = (order * math.ceil(steps * per_step / max(1, len(order))))
    order = order[:steps * per_step]
    mine = order[rank::world_size]
    return [[(i, epoch) for i in mine[s * batch_size:(s + 1) * batch_size]] for s in range(steps)]
