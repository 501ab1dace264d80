"""Sender alignment (features = warp the sender's map, points = encode the sender's aligned points)
and the nearest / bilinear resampling of the warp."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import aligned_sender_points, fuse_frame, fuse_maps, receiver_grid_views
from coff.fusion.warp import coverage_masks, warp_batch
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import invert, pose_to_matrix, sender_to_receiver, transform_points
from coff.model.config import ModelConfig
from coff.model.detector import CooperativeDetector

GRID = BEVGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0))  # map (40, 40)


@pytest.fixture(scope="module")
def detector() -> CooperativeDetector:
    torch.manual_seed(0)
    cfg = ModelConfig(grid=GRID, pfn_channels=8, block1_channels=16, block2_channels=16, up_channels=8, channels=16)
    return CooperativeDetector(cfg).eval()


def motion(yaw: float, tx: float, ty: float) -> np.ndarray:
    T = np.identity(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = (tx, ty)
    return T


def test_aligned_points_are_cropped_to_the_senders_range_then_moved():
    pts = np.array([[5.0, 1.0, -1.0, 0.3], [-3.0, 0.0, -1.0, 0.4], [10.0, 20.0, 0.0, 0.5]], dtype=np.float32)
    T = motion(math.pi / 2, 2.0, -1.0)
    out = aligned_sender_points(pts, T, GRID)  # only the first point lies in the sender's own grid
    np.testing.assert_allclose(out, [[2.0 - 1.0, -1.0 + 5.0, -1.0, 0.3]], atol=1e-6)


def test_coverage_masks_equal_the_warps_overlap_masks():
    transforms = [motion(0.3, 5.0, -2.0), motion(math.pi, 30.0, 1.0), motion(0.0, 100.0, 0.0)]
    maps = torch.rand(3, 4, *GRID.map_shape)
    _, masks = warp_batch(maps, transforms, GRID)
    assert np.array_equal(coverage_masks(transforms, GRID), masks.numpy())
    assert not coverage_masks(transforms, GRID)[2].any()  # a sender 100 m ahead covers nothing


def test_points_alignment_masks_but_never_resamples():
    maps = torch.rand(2, 4, *GRID.map_shape)
    T = [motion(0.7, 3.0, 2.0), motion(-2.0, 10.0, -5.0)]
    views, masks = receiver_grid_views(maps, T, GRID, FusionConfig(align="points"))
    assert torch.equal(views, maps * masks[:, None])


def test_same_pose_sender_gives_the_same_fused_map_under_both_alignments(detector):
    """A sender at the receiver's pose: warp is an exact copy and aligned points are its own points."""
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(1, 30, (2000, 2)) * [1, 1] - [0, 15], rng.uniform(-2, 0.5, 2000),
                rng.uniform(0, 1, 2000)].astype(np.float32)
    pose = pose_to_matrix([0, 0, 1.8, 0, 0, 0])
    frame = CoopFrame("s", "000000", [AgentObservation(1, pose, pts), AgentObservation(2, pose, pts[::-1].copy())],
                      GroundTruth(np.zeros((0, 7)), np.zeros(0, dtype=int)))
    with torch.no_grad():
        feats = fuse_frame(detector, frame, "fcooper", FusionConfig(align="features"))
        points = fuse_frame(detector, frame, "fcooper", FusionConfig(align="points"))
    assert torch.allclose(feats, points, atol=1e-5)


def test_points_alignment_encodes_the_sender_in_the_receiver_frame(detector):
    """align=points: the sender's map equals the encoding of its points moved into the receiver frame."""
    rng = np.random.default_rng(2)
    world = np.c_[rng.uniform(5, 28, (3000, 2)) - [0, 12], rng.uniform(-1.5, 0.5, 3000), rng.uniform(0, 1, 3000)]
    receiver = pose_to_matrix([0, 0, 1.8, 0, 0, 0])
    sender = pose_to_matrix([4, 2, 1.8, 0, 30, 0])
    sender_pts = transform_points(world.astype(np.float32), invert(sender))
    frame = CoopFrame("s", "000000", [AgentObservation(1, receiver, np.zeros((0, 4), np.float32)),
                                      AgentObservation(2, sender, sender_pts)],
                      GroundTruth(np.zeros((0, 7)), np.zeros(0, dtype=int)))
    T = sender_to_receiver(sender, receiver)
    with torch.no_grad():
        fused = fuse_frame(detector, frame, "fcooper", FusionConfig(align="points"))
        expected_sender = detector.encode(torch.from_numpy(aligned_sender_points(sender_pts, T, GRID)))
        empty = detector.encode(torch.zeros(0, 4))
        expected, _ = fuse_maps(empty, [expected_sender], [T], GRID, "fcooper", FusionConfig(align="points"))
    assert torch.allclose(fused, expected, atol=1e-6)
    mask = torch.from_numpy(coverage_masks([T], GRID)[0])
    assert torch.all(fused[:, ~mask] == 0)  # nothing outside the sender's own range


def test_nearest_resampling_moves_a_cell_without_smearing_it():
    """Known answer: a half-cell shift smears one cell over two with bilinear, copies it with nearest."""
    H, W = GRID.map_shape
    m = torch.zeros(1, 1, H, W)
    m[0, 0, 20, 10] = 1.0
    T = [motion(0.0, 0.3 * GRID.map_cell, 0.0)]  # 0.3 cell along +x
    bilinear, _ = warp_batch(m, T, GRID, "bilinear")
    nearest, _ = warp_batch(m, T, GRID, "nearest")
    assert int((bilinear > 0).sum()) == 2 and math.isclose(float(bilinear.sum()), 1.0, rel_tol=1e-5)
    assert int((nearest > 0).sum()) == 1 and float(nearest[0, 0, 20, 10]) == 1.0


def test_bad_alignment_or_resampling_is_refused():
    with pytest.raises(ValueError, match="align"):
        FusionConfig(align="boxes")
    with pytest.raises(ValueError, match="resample"):
        FusionConfig(resample="cubic")
