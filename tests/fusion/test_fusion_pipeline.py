"""Pipeline: sender selection, early/late fusion, fuse_frame / detect_frame on a tiny real detector, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from coff.cli import main
from coff.data.opv2v import write_frame
from coff.data.types import AgentObservation, CoopFrame, Detections, GroundTruth
from coff.fusion.config import FusionConfig
from coff.fusion.early import merge_points
from coff.fusion.late import late_fusion
from coff.fusion.pipeline import (METHODS, CooperativeInference, detect_frame, detect_frame_with_info, fuse_frame,
                                  fuse_frame_with_info, fuse_maps, select_senders, sender_transforms)
from coff.fusion.warp import warp_batch
from coff.geometry.boxes import transform_boxes
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import invert, pose_to_matrix, sender_to_receiver, transform_points
from coff.model.config import ModelConfig
from coff.model.detector import CooperativeDetector

GRID = BEVGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0))  # map (40, 40)


@pytest.fixture(scope="module")
def detector() -> CooperativeDetector:
    torch.manual_seed(0)
    cfg = ModelConfig(grid=GRID, pfn_channels=8, block1_channels=16, block2_channels=16, up_channels=8,
                      channels=16)
    return CooperativeDetector(cfg).eval()


def world_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points (world frame) on a ground plane and on four car-sized blocks; the blocks' boxes."""
    boxes = np.array([[18, 2, 0.8, 3.9, 1.6, 1.5, 0.2], [30, -6, 0.8, 4.2, 1.8, 1.6, 1.4],
                      [25, 9, 0.8, 3.9, 1.6, 1.5, -0.5], [40, 3, 0.8, 4.5, 1.8, 1.6, 0.0]])
    clouds = [np.column_stack([rng.uniform(0, 60, 3000), rng.uniform(-25, 25, 3000), np.zeros(3000)])]
    for x, y, z, l, w, h, yaw in boxes:
        local = rng.uniform([-l / 2, -w / 2, -h / 2], [l / 2, w / 2, h / 2], size=(400, 3))
        c, s = np.cos(yaw), np.sin(yaw)
        clouds.append(local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + (x, y, z))
    xyz = np.concatenate(clouds)
    return np.column_stack([xyz, rng.uniform(0, 1, len(xyz))]).astype(np.float32), boxes


def make_frame(poses: list[list[float]], seed: int = 0) -> CoopFrame:
    """Every agent sees the same world points (in its own sensor frame) from its OPV2V pose."""
    rng = np.random.default_rng(seed)
    points_world, boxes = world_scene(rng)
    agents = []
    for cav_id, pose in enumerate(poses):
        T = pose_to_matrix(pose)
        agents.append(AgentObservation(cav_id=cav_id, pose=T, points=transform_points(points_world, invert(T))))
    return CoopFrame("scene", "000068", agents, GroundTruth(boxes=boxes, ids=np.arange(len(boxes))))


RECEIVER = [0.0, 0.0, 1.8, 0.0, 0.0, 0.0]


def test_select_senders_nearest_first_in_frame_order():
    frame = make_frame([RECEIVER, [40, 0, 1.8, 0, 0, 0], [5, 0, 1.8, 0, 0, 0], [90, 0, 1.8, 0, 0, 0],
                        [12, 0, 1.8, 0, 0, 0]])
    kept = select_senders(frame, FusionConfig(max_senders=3))
    assert [a.cav_id for a in kept] == [1, 2, 4]  # 90 m dropped; frame order kept
    assert [a.cav_id for a in select_senders(frame, FusionConfig(max_senders=1))] == [2]
    assert [a.cav_id for a in select_senders(frame, FusionConfig(comm_range_m=20.0))] == [2, 4]
    assert select_senders(frame, FusionConfig(max_senders=0)) == []


def test_merge_points_is_transform_and_concat():
    rng = np.random.default_rng(1)
    receiver_pts = rng.normal(size=(5, 4)).astype(np.float32)
    sender_pts = rng.normal(size=(3, 4)).astype(np.float32)
    T = sender_to_receiver(pose_to_matrix([3, 1, 1.8, 0, 40, 0]), pose_to_matrix(RECEIVER))
    merged = merge_points(receiver_pts, [sender_pts], [T])
    assert merged.shape == (8, 4) and merged.dtype == np.float32
    assert np.array_equal(merged[:5], receiver_pts)
    expected_xyz = sender_pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(merged[5:, :3], expected_xyz, atol=1e-5)
    assert np.array_equal(merged[5:, 3], sender_pts[:, 3])  # intensity travels unchanged


def test_late_fusion_moves_boxes_suppresses_duplicates_and_crops():
    T = sender_to_receiver(pose_to_matrix([10, 0, 1.8, 0, 90, 0]), pose_to_matrix(RECEIVER))
    receiver = Detections(np.array([[15.0, 2.0, -1, 3.9, 1.6, 1.5, 0.0]]), np.array([0.6]))
    # in the sender frame (facing +y of the receiver): the same car, a new one, one outside the grid
    same_car = transform_boxes(np.array([[15.2, 2.0, -1, 3.9, 1.6, 1.5, 0.05]]), invert(T))
    new_car = transform_boxes(np.array([[25.0, -8.0, -1, 3.9, 1.6, 1.5, 1.0]]), invert(T))
    outside = transform_boxes(np.array([[-5.0, 0.0, -1, 3.9, 1.6, 1.5, 0.0]]), invert(T))
    sender = Detections(np.concatenate([same_car, new_car, outside]), np.array([0.9, 0.5, 0.99]))
    fused = late_fusion(receiver, [sender], [T], GRID, nms_iou=0.15)
    assert len(fused) == 2
    assert fused.scores.tolist() == [0.9, 0.5]  # the sender's higher-scoring duplicate wins
    assert np.allclose(fused.boxes[0], [15.2, 2.0, -1, 3.9, 1.6, 1.5, 0.05], atol=1e-9)
    assert np.allclose(fused.boxes[1], [25.0, -8.0, -1, 3.9, 1.6, 1.5, 1.0], atol=1e-9)


def test_identical_sender_fcooper_is_receiver_and_coff_is_x_times_y(detector):
    frame = make_frame([RECEIVER, RECEIVER])
    with torch.no_grad():
        receiver_map = fuse_frame(detector, frame, "ego", FusionConfig())
        assert torch.count_nonzero(receiver_map) > 0
        assert torch.equal(fuse_frame(detector, frame, "fcooper", FusionConfig()), receiver_map)
        for s_mode in ("relative", "mean_l2", "per_channel"):
            fused, [info] = fuse_frame_with_info(detector, frame, "coff", FusionConfig.paper(s_mode=s_mode))
            assert np.all(info.s == 0) and np.allclose(info.x, 1.2)  # S = 0 -> X = 0 / (A_o/A) + c1
            assert torch.allclose(fused, 2.0 * 1.2 * receiver_map)  # features >= 0: max(F, 1.2F) = 1.2F
        noenh = fuse_frame(detector, frame, "coff_noenh", FusionConfig())
        assert torch.allclose(noenh, 1.2 * receiver_map)


def test_fuse_frame_equals_manual_encode_warp_fuse(detector):
    frame = make_frame([RECEIVER, [12, -3, 1.8, 0, 150, 0], [6, 8, 1.8, 0, -70, 0]])
    cfg = FusionConfig()
    with torch.no_grad():
        maps = torch.stack([detector.encode(torch.from_numpy(a.points)) for a in frame.agents])
        transforms = sender_transforms(frame.receiver, frame.senders)
        warped, masks = warp_batch(maps[1:], transforms, GRID)
        expected = maps[0].clone()
        for k in range(2):
            expected = torch.where(masks[k][None], torch.maximum(expected, warped[k]), expected)
        assert torch.allclose(fuse_frame(detector, frame, "fcooper", cfg), expected, atol=1e-5)
        via_maps, infos = fuse_maps(maps[0], list(maps[1:]), transforms, GRID, "coff", cfg)
        assert torch.allclose(fuse_frame(detector, frame, "coff", cfg), via_maps, atol=1e-5)
        assert len(infos) == 2 and all(0 < i.overlap_fraction < 1 for i in infos)
        early = fuse_frame(detector, frame, "early", cfg)
        merged = merge_points(frame.receiver.points, [a.points for a in frame.senders], transforms)
        assert torch.allclose(early, detector.encode(torch.from_numpy(merged)), atol=1e-5)


def test_fuse_frame_is_differentiable_through_warp_and_coff(detector):
    frame = make_frame([RECEIVER, [10, 4, 1.8, 0, 30, 0]])
    detector.zero_grad()
    fused = fuse_frame(detector, frame, "coff", FusionConfig())
    fused.square().mean().backward()
    grads = [p.grad for p in detector.encoder.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    detector.zero_grad()


def test_detect_frame_all_methods(detector):
    frame = make_frame([RECEIVER, [10, 4, 1.8, 0, 30, 0], [20, -5, 1.8, 0, 180, 0]])
    with torch.no_grad():  # a random-init head scores ~0.01 everywhere: keep its top 0.5 % (fast NMS)
        ego_scores = torch.sigmoid(detector.head(fuse_frame(detector, frame, "ego", FusionConfig())[None]).cls)
    threshold = float(torch.quantile(ego_scores.flatten(), 0.995))
    for method in METHODS:
        dets, infos = detect_frame_with_info(detector, frame, method, FusionConfig(), score_threshold=threshold)
        assert isinstance(dets, Detections) and len(dets) > 0
        assert len(dets) <= FusionConfig().max_boxes
        assert GRID.contains(dets.boxes[:, :2]).all()
        assert np.all(np.diff(dets.scores) <= 0)  # sorted by score after NMS
        assert len(infos) == (2 if method in ("fcooper", "coff", "coff_noenh", "attfuse") else 0)
    with pytest.raises(ValueError, match="unknown"):
        detect_frame(detector, frame, "mystery", FusionConfig())
    with pytest.raises(ValueError):
        fuse_frame(detector, frame, "late", FusionConfig())


def test_cooperative_inference_matches_detect_frame(detector):
    frame = make_frame([RECEIVER, [10, 4, 1.8, 0, 30, 0]])
    infer = CooperativeInference(detector, FusionConfig(), device="cpu", score_threshold=0.0102)
    direct = detect_frame(detector, frame, "coff", FusionConfig(), score_threshold=0.0102)
    via = infer(frame, "coff")
    assert np.array_equal(via.boxes, direct.boxes) and np.array_equal(via.scores, direct.scores)



def test_detect_writes_one_json_per_frame(tmp_path):
    torch.manual_seed(0)
    cfg = ModelConfig(grid=BEVGrid(x_range=(0.0, 32.0), y_range=(-16.0, 16.0)), pfn_channels=8,
                      block1_channels=16, block2_channels=16, up_channels=8, channels=16)
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    state = {k: v.contiguous() for k, v in CooperativeDetector(cfg).state_dict().items()}
    save_file(state, str(ckpt / "model.safetensors"))
    cfg.to_yaml(ckpt / "config.yaml")
    data = tmp_path / "data"
    for k, stamp in enumerate(("000068", "000070")):
        frame = make_frame([RECEIVER, [10, 4, 1.8, 0, 30, 0]], seed=k)
        frame.timestamp = stamp
        write_frame(data, "test", frame)
    fusion_yaml = tmp_path / "fusion.yaml"
    fusion_yaml.write_text("s_mode: per_channel\ny: 1.5\n")
    out = tmp_path / "preds"
    rc = main(["detect", "--data", str(data), "--split", "test", "--method", "coff", "--weights", str(ckpt),
               "--out", str(out), "--fusion-config", str(fusion_yaml), "--score-threshold", "0.0",
               "--device", "cpu"])
    assert rc == 0
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.json"))
    assert files == ["scene/000068.json", "scene/000070.json"]
    record = json.loads((out / "scene" / "000068.json").read_text())
    assert record["method"] == "coff" and record["frame"] == {"scenario": "scene", "timestamp": "000068",
                                                               "receiver": 0}
    assert record["model_id"].startswith("pillars-")
    assert len(record["boxes"]) == len(record["scores"]) and np.shape(record["boxes"])[1:] == (7,)
    assert len(record["fusion"]) == 1 and record["fusion"][0]["s_mode"] == "per_channel"
    assert len(record["fusion"][0]["s"]) == 16  # one S per channel
    assert main(["detect", "--data", str(data), "--scenario", "nope", "--weights", str(ckpt),
                 "--out", str(out)]) == 2
