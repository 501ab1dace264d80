"""CooperativeDetector: shapes, zero background, gradients, decoding, loading, configs."""
import math

import numpy as np
import pytest
import torch

from coff.data.errors import DataError
from coff.geometry.grid import BEVGrid
from coff.model.config import DEFAULT_CONFIG_PATH, ModelConfig, TrainConfig, load_config
from coff.model.detector import CooperativeDetector, load_detector
from coff.model.voxelize import PillarVoxelizer
from coff.train.synthetic import synthetic_frames, tiny_model_config


def _det(**overrides) -> CooperativeDetector:
    torch.manual_seed(0)
    return CooperativeDetector(tiny_model_config(**overrides))


def test_forward_backward_two_vehicle_batch():
    det = _det().train()
    frame = synthetic_frames(1, seed=1)[0]
    maps = det.encode_batch([torch.from_numpy(a.points) for a in frame.agents])  # receiver, sender
    assert maps.shape == (2, 64, 32, 32)
    fused = torch.maximum(maps[0], maps[1])[None]  # stand-in for a fusion strategy
    gt = torch.from_numpy(frame.gt_in_receiver_frame()).float()
    out = det.head(fused)
    assert out.cls.shape == (1, 2, 32, 32) and out.reg.shape == (1, 14, 32, 32) and out.dir.shape == (1, 4, 32, 32)
    losses = det.loss(out, [gt[:2]])
    assert set(losses) == {"total", "cls", "reg", "dir"}
    assert all(torch.isfinite(v) for v in losses.values()) and losses["reg"] > 0
    losses["total"].backward()
    for p in (det.encoder.linear.weight, det.backbone.block1[0].weight, det.anchor_head.conv_cls.weight,
              det.anchor_head.conv_reg.weight, det.anchor_head.conv_dir.weight):
        assert p.grad is not None and p.grad.abs().sum() > 0


def test_background_is_exactly_zero_far_from_points():
    det = _det().eval()
    g = det.cfg.grid
    points = torch.tensor([[5.0, 0.0, -1.0, 0.5], [5.1, 0.2, -0.5, 0.5], [20.0, 10.0, 0.0, 0.1]])
    with torch.no_grad():
        bev = det.encode(points)  # (C, H, W)
    assert bev.shape == (64, 32, 32) and bev.min() >= 0
    occupied = bev.abs().sum(0) > 0  # (H, W)
    ys, xs = np.nonzero(occupied.numpy())
    cx = g.x_range[0] + (xs + 0.5) * g.map_cell
    cy = g.y_range[0] + (ys + 0.5) * g.map_cell
    # dilation 3 at 0.8 m map cells: nothing non-zero beyond ~1.6 m of a point
    dist = np.min(np.hypot(cx[:, None] - points[:, 0].numpy(), cy[:, None] - points[:, 1].numpy()), axis=1)
    assert dist.max() < 2.5 and occupied.sum() > 0
    with torch.no_grad():
        empty = det.encode(torch.zeros(0, 4))
        outside = det.encode(torch.tensor([[-5.0, 0.0, 0.0, 1.0], [5.0, 0.0, 5.0, 1.0]]))  # behind / above range
    assert torch.count_nonzero(empty) == 0 and torch.count_nonzero(outside) == 0


def test_voxelizer_first_n_points_and_features():
    grid = BEVGrid((0.0, 4.0), (-2.0, 2.0), (-3.0, 1.0), 0.4, 2)
    vox = PillarVoxelizer(grid, max_points_per_pillar=2)
    pts = torch.tensor([[0.1, -1.9, 0.0, 1.0], [0.3, -1.7, 0.5, 0.0], [0.2, -1.8, -1.0, 0.5],  # 3 in cell (0, 0)
                        [3.9, 1.9, 0.0, 0.2]])  # cell (9, 9)
    p = vox([pts])
    assert p.points_per_pillar.tolist() == [2, 1] and p.pillar_cell.tolist() == [0, 99]
    f = p.features
    assert f[:2, :4].tolist() == pts[:2].tolist()  # the first two points in input order are kept
    assert torch.allclose(f[0, 4:7], pts[0, :3] - pts[:2, :3].mean(0))
    assert torch.allclose(f[0, 7:9], torch.tensor([0.1 - 0.2, -1.9 - (-1.8)]), atol=1e-6)
    assert p.occupied.sum() == 2 and p.occupied[0, 0, 0] and p.occupied[0, 9, 9]


def test_encode_batch_matches_single_encode_in_eval():
    det = _det().eval()
    frames = synthetic_frames(1, seed=2)[0]
    clouds = [torch.from_numpy(a.points) for a in frames.agents]
    with torch.no_grad():
        batch = det.encode_batch(clouds)
        single = torch.stack([det.encode(c) for c in clouds])
    assert torch.allclose(batch, single, atol=1e-5)


def test_default_grid_is_360_and_the_front_crop_still_works():
    cfg, _ = load_config(DEFAULT_CONFIG_PATH)
    assert cfg.grid.map_shape == (100, 176) and cfg.channels == 128
    torch.manual_seed(0)
    front = ModelConfig(grid=BEVGrid((0.0, 70.4), (-40.0, 40.0), (-3.0, 1.0), 0.4, 2))
    det = CooperativeDetector(front).eval()
    pts = torch.rand(2000, 4) * torch.tensor([70.0, 80.0, 3.0, 1.0]) + torch.tensor([0.0, -40.0, -2.5, 0.0])
    with torch.no_grad():
        assert det.encode(pts).shape == (128, 100, 88)
    wide = ModelConfig(grid=cfg.grid, block1_layers=0, block2_layers=0)
    det360 = CooperativeDetector(wide).eval()
    with torch.no_grad():
        bev = det360.encode(pts - torch.tensor([35.0, 0, 0, 0]))
        out = det360.head(bev[None])
    assert bev.shape == (128, 100, 176) and out.cls.shape == (1, 2, 100, 176)
    assert det360.anchor_head.anchors.shape == (2 * 100 * 176, 7)


def test_decode_keeps_boxes_inside_grid_and_sorted():
    det = _det().eval()
    frame = synthetic_frames(1, seed=4)[0]
    with torch.no_grad():
        dets = det.decode(det.head(det.encode(torch.from_numpy(frame.receiver.points))[None]),
                          score_threshold=0.0, max_boxes=30)[0]
    g = det.cfg.grid
    assert 0 < len(dets) <= 30
    assert np.all(np.diff(dets.scores) <= 0)
    assert np.all((dets.boxes[:, 0] >= g.x_range[0]) & (dets.boxes[:, 0] < g.x_range[1]))
    assert np.all((dets.boxes[:, 1] >= g.y_range[0]) & (dets.boxes[:, 1] < g.y_range[1]))


def test_decode_keeps_a_crowded_lot():
    """A 360-degree parking lot holds ~250 counted cars: 300 separated confident anchors give 300 boxes
    at the decode defaults (FusionConfig's), where the front grid's cap of 100 cut the list."""
    from coff.fusion.config import FusionConfig
    from coff.fusion.pipeline import decode_heads
    from coff.model.head import HeadOutput
    cfg, _ = load_config(DEFAULT_CONFIG_PATH)
    det = CooperativeDetector(ModelConfig(grid=cfg.grid, block1_layers=0, block2_layers=0)).eval()
    A, (H, W) = cfg.num_anchors_per_cell, cfg.grid.map_shape
    cls = torch.full((1, A, H, W), -10.0)
    # anchor 0 lies along x: cells (0.8 m) 6.4 m apart along x, 3.2 m across
    rows, cols = torch.meshgrid(torch.arange(2, H, 4), torch.arange(2, W, 8), indexing="ij")
    rows, cols = rows.flatten()[:300], cols.flatten()[:300]
    cls[0, 0, rows, cols] = torch.linspace(4.0, 1.0, 300)  # distinct scores, all above 0.5
    out = HeadOutput(cls, torch.zeros(1, A * 7, H, W), torch.zeros(1, A * 2, H, W))
    dets = decode_heads(det, out, FusionConfig(), 0.1)[0]
    assert len(dets) == 300  # the anchors themselves (zero regression), none overlapping
    anchors = det.anchor_head.anchors.view(A, H, W, 7)[0, rows, cols].double().numpy()
    by_place = lambda b: b[np.lexsort((b[:, 1], b[:, 0]))]
    np.testing.assert_allclose(by_place(dets.boxes)[:, :6], by_place(anchors)[:, :6], atol=1e-4)  # yaw: dir bins
    assert np.all(np.diff(dets.scores) <= 0)
    assert len(det.decode(out, score_threshold=0.1, max_boxes=100, pre_nms=1000)[0]) == 100


def test_save_load_round_trip_and_model_id(tmp_path):
    from safetensors.torch import save_file

    det = _det().eval()
    save_file({k: v.contiguous() for k, v in det.state_dict().items()}, str(tmp_path / "model.safetensors"))
    det.cfg.to_yaml(tmp_path / "config.yaml")
    loaded = load_detector(tmp_path)
    pts = torch.from_numpy(synthetic_frames(1, seed=5)[0].receiver.points)
    with torch.no_grad():
        assert torch.equal(det.encode(pts), loaded.encode(pts))
    assert loaded.model_id == load_detector(tmp_path / "model.safetensors").model_id
    assert loaded.model_id != det.model_id  # weights version differs from an un-loaded model
    other = _det(anchor_z=-0.9)
    assert other.model_id != det.model_id
    with pytest.raises(FileNotFoundError):
        load_detector(tmp_path / "missing")


def test_model_id_is_the_hash_of_the_config_yaml_and_follows_a_config_changed_in_place():
    import dataclasses
    import hashlib

    import yaml

    det = _det()
    text = yaml.safe_dump(det.cfg.to_dict(), sort_keys=True) + det.weights_version  # the id's definition
    assert det.model_id == f"{det.cfg.name}-{hashlib.sha256(text.encode()).hexdigest()[:12]}"
    before = det.model_id
    det.cfg = dataclasses.replace(det.cfg, grid=BEVGrid(x_range=(-20.0, 20.0)))  # as --grid 360 widens a config
    assert det.model_id != before
    assert load_detector("fcooper").model_id == "pillars-62ada8880afe"  # the shipped weights' id, in every message


def test_config_yaml_round_trip_and_unknown_key(tmp_path):
    cfg = tiny_model_config(anchor_rotations=(0.0, math.pi / 2))
    cfg.to_yaml(tmp_path / "m.yaml")
    assert ModelConfig.from_yaml(tmp_path / "m.yaml") == cfg
    model_cfg, train_cfg = load_config(DEFAULT_CONFIG_PATH)
    assert model_cfg == ModelConfig() and train_cfg == TrainConfig()  # the YAML repeats the defaults
    (tmp_path / "bad.yaml").write_text("model:\n  grid:\n    cell: 0.4\n    cel: 1\n")
    with pytest.raises(DataError, match=r"bad.yaml \[model.grid.cel\]"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "bad2.yaml").write_text("train:\n  lr: 0.1\n  epoch: 3\n")
    with pytest.raises(DataError, match=r"train.epoch"):
        load_config(tmp_path / "bad2.yaml")


def test_load_detector_ships_default_weights_and_refuses_missing(tmp_path):
    from coff.model.detector import load_detector

    detector = load_detector("default")
    assert detector.weights_version != "init" and not detector.training
    with pytest.raises(FileNotFoundError, match="weights not found"):
        load_detector(tmp_path / "absent.safetensors")
