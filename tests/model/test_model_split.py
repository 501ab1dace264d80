"""The two split points (backbone / extractor + RPN) and the absolute-x,y ablation of the pillar features."""
import numpy as np
import pytest
import torch

from coff.model.voxelize import PillarVoxelizer
from coff.train.synthetic import synthetic_frames, tiny_model_config


def test_extractor_split_runs_rpn_after_fusion_and_trains(make_detector):
    det = make_detector(split="extractor", extractor_channels=8)
    assert det.rpn is not None and make_detector().rpn is None
    frames = synthetic_frames(2, seed=3)
    maps = det.encode_batch([torch.from_numpy(f.receiver.points) for f in frames])  # exchanged map
    assert maps.shape[1] == det.cfg.channels and maps.shape[2:] == det.cfg.grid.map_shape
    out = det.head(maps)
    assert out.cls.shape[2:] == maps.shape[2:]
    loss = det.loss(out, [torch.from_numpy(f.gt_in_receiver_frame()).float() for f in frames])["total"]
    loss.backward()
    for p in (det.backbone.blocks[0].weight, det.rpn.block1[0].weight, det.rpn.block2[0].weight):
        assert p.grad is not None and p.grad.abs().sum() > 0


def test_extractor_map_is_zero_far_from_points(make_detector):
    det = make_detector(split="extractor", extractor_channels=8).eval()
    points = torch.tensor([[5.0, 0.2, -1.0, 0.5], [5.1, 0.3, -0.5, 0.5]])
    with torch.no_grad():
        m = det.encode(points)
    occupied = m.abs().amax(dim=0) > 0
    rows, cols = torch.nonzero(occupied, as_tuple=True)
    cell = det.cfg.grid.map_cell
    xs = det.cfg.grid.x_range[0] + (cols.float() + 0.5) * cell
    ys = det.cfg.grid.y_range[0] + (rows.float() + 0.5) * cell
    # dilation 3 at map resolution: nothing farther than ~1.5 map cells (+ the cell itself) from a point
    assert occupied.any() and float(torch.hypot(xs - 5.05, ys - 0.25).max()) <= 2.5 * cell


def test_without_absolute_xy_a_whole_pillar_shift_shifts_the_pseudo_image(make_detector):
    """Known answer: with offsets only, moving the cloud by k pillars moves the PFN output by k cells."""
    cfg = tiny_model_config(absolute_xy=False)
    det = make_detector(absolute_xy=False).eval()
    g = cfg.grid
    rng = np.random.default_rng(0)
    # Points well inside the grid, pillar-aligned shift of 3 columns and 2 rows (z, intensity unchanged).
    pts = np.c_[rng.uniform(g.x_range[0] + 2, g.x_range[0] + 6, 200), rng.uniform(-2, 2, 200),
                rng.uniform(-1.5, 0.5, 200), rng.uniform(0, 1, 200)].astype(np.float32)
    shifted = pts.copy()
    shifted[:, 0] += 3 * g.cell
    shifted[:, 1] += 2 * g.cell

    def pseudo(voxelizer, p):
        with torch.no_grad():
            return det.encoder(voxelizer([torch.from_numpy(p)]))[0]  # (C, ny, nx)

    a, b = pseudo(det.voxelizer, pts), pseudo(det.voxelizer, shifted)
    assert torch.allclose(torch.roll(a, shifts=(2, 3), dims=(1, 2)), b, atol=1e-5)
    with_xy = PillarVoxelizer(g, cfg.max_points_per_pillar, absolute_xy=True)
    assert not torch.allclose(torch.roll(pseudo(with_xy, pts), (2, 3), (1, 2)), pseudo(with_xy, shifted), atol=1e-3)
    assert torch.all(det.voxelizer([torch.from_numpy(pts)]).features[:, :2] == 0)


def test_unknown_split_is_refused():
    with pytest.raises(ValueError, match="split"):
        tiny_model_config(split="middle")
