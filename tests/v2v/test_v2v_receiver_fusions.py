"""The V2V receiver's fusion choices: every map-level strategy, AttFuse included, without a network."""
import argparse
import json
import queue
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from coff.cli import build_parser
from coff.fusion.config import FusionConfig
from coff.fusion.defence import DefenceConfig
from coff.fusion.pipeline import MAP_METHODS, decode_heads, fuse_maps
from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import pose_to_matrix, sender_to_receiver
from coff.model.config import ModelConfig
from coff.model.detector import CooperativeDetector
from coff.v2v.checks import CheckConfig, MessageChecker, ReceiverSpec
from coff.v2v.keys import TrustStore, generate_keys, load_private_key
from coff.v2v.message import encode_message
from coff.v2v.nodes import FUSIONS, Clock, FrameInbox, ReceiverConfig, _receive_frame
from coff.v2v.transport import Liveliness, Received, data_key

GRID = BEVGrid(x_range=(0.0, 25.6), y_range=(-12.8, 12.8), z_range=(-3.0, 1.0), cell=0.8, stride=2)
SCENARIO, RECEIVER, SENDER, STAMP = "town", 10, 11, "000068"
SENDER_POSE = (6.0, 2.0, 0.0, 0.0, 15.0, 0.0)  # x, y, z, roll, yaw, pitch (degrees)


def _config(tmp_path, fusion: str) -> ReceiverConfig:
    return ReceiverConfig(data=str(tmp_path), split="test", scenario=SCENARIO, cav=RECEIVER, trust=str(tmp_path),
                          out=str(tmp_path), fusion=fusion, defence=DefenceConfig(enabled=False),
                          score_threshold=0.005)  # low enough that the untrained detector returns boxes


def test_every_receiver_fusion_is_a_map_strategy_and_attfuse_is_one(tmp_path):
    assert "attfuse" in FUSIONS and set(FUSIONS) <= set(MAP_METHODS)
    for fusion in FUSIONS:
        assert _config(tmp_path, fusion).fusion == fusion
    with pytest.raises(ValueError, match="fusion must be one of"):
        _config(tmp_path, "late")  # box level: the wire carries maps


def _subcommand(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]


def test_cli_fusion_choices_are_the_nodes():
    receiver = _subcommand(_subcommand(build_parser(), "node"), "receiver")
    assert next(a.choices for a in receiver._actions if "--fusion" in a.option_strings) == FUSIONS
    base = ["node", "receiver", "--data", "d", "--scenario", "s", "--cav", "1", "--trust", "t", "--out", "o"]
    for fusion in FUSIONS:
        assert build_parser().parse_args(base + ["--fusion", fusion]).fusion == fusion
    with pytest.raises(SystemExit):
        build_parser().parse_args(base + ["--fusion", "late"])


class _OneMessage(Liveliness):
    """A transport whose inbox already holds the sender's message."""

    def __init__(self, data: bytes):
        super().__init__()
        self.inbox: queue.Queue[Received] = queue.Queue()
        self.inbox.put(Received(data_key(SCENARIO, SENDER), data, time.time_ns()))


def _cloud(seed: int, offset) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cars = [rng.uniform(-1, 1, (80, 3)) * (2.1, 0.9, 0.7) + (x, y, -0.9) for x, y in ((8, -3), (15, 4), (20, -6))]
    xyz = np.concatenate(cars) - np.asarray(offset)
    return np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32)


def _one_sender(tmp_path, fusion: str, seq: int):
    """A tiny detector, a receiver at the origin, one signed sender message of frame STAMP, the config and checker."""
    torch.manual_seed(0)
    detector = CooperativeDetector(ModelConfig(grid=GRID, pfn_channels=8, block1_channels=16, block1_layers=1,
                                               block2_channels=16, block2_layers=1, channels=32)).eval()
    key = load_private_key(generate_keys([SENDER], tmp_path / "keys")[SENDER])
    receiver = SimpleNamespace(points=_cloud(0, (0, 0, 0)), pose=pose_to_matrix([0, 0, 0, 0, 0, 0]))
    with torch.no_grad():
        sender_map = detector.encode(torch.from_numpy(_cloud(1, SENDER_POSE[:3])))  # (C, H, W), the sender's frame
    message = encode_message(sender_map, sender=SENDER, seq=seq, gen_ns=0, scenario=SCENARIO, frame=STAMP,
                             pose=SENDER_POSE, grid=GRID, model=str(detector.model_id), encoding="dense32",
                             private_key=key)
    cfg = _config(tmp_path, fusion)
    (tmp_path / "predictions").mkdir()
    checker = MessageChecker(TrustStore.from_dir(tmp_path / "keys" / "trust"), ReceiverSpec.of_detector(detector),
                             CheckConfig(value_bound=1e6))
    return detector, receiver, sender_map, message, cfg, checker


def test_receiver_fuses_an_arrived_map_with_attfuse(tmp_path, one_thread):
    detector, receiver, sender_map, message, cfg, checker = _one_sender(tmp_path, "attfuse", seq=1)
    receiver_pose = receiver.pose
    inbox = FrameInbox(_OneMessage(message), checker, data_key(SCENARIO, RECEIVER))
    dataset = SimpleNamespace(agent=lambda scenario, cav, stamp: receiver)
    stats = _receive_frame(cfg, detector, dataset, Clock("frame"), checker, inbox, 0, STAMP, None)
    assert stats["fusion"] == "attfuse" and stats["senders_used"] == [SENDER] and stats["rejections"] == {}
    # the same fusion offline, from the same maps
    T = sender_to_receiver(pose_to_matrix(list(SENDER_POSE)), receiver_pose)
    with torch.no_grad():
        own_map = detector.encode(torch.from_numpy(receiver.points))
        fused, _ = fuse_maps(own_map, [sender_map], [T], GRID, "attfuse", FusionConfig())
        fcooper, _ = fuse_maps(own_map, [sender_map], [T], GRID, "fcooper", FusionConfig())
        expected = decode_heads(detector, detector.head(fused[None]), cfg.fusion_cfg, cfg.score_threshold)[0]
    assert not torch.equal(fused, fcooper)  # the sender changed the map, and not by a max
    prediction = json.loads((tmp_path / "predictions" / f"{STAMP}.json").read_text())
    assert prediction["fusion"] == "attfuse" and stats["boxes"] == len(expected) == len(prediction["scores"]) > 0
    np.testing.assert_allclose(np.sort(prediction["scores"]), np.sort(expected.scores), atol=2e-5)


def test_a_frame_without_a_new_message_fuses_the_senders_earlier_map_and_says_so(tmp_path, one_thread):
    detector, receiver, _, message, cfg, checker = _one_sender(tmp_path, "coff", seq=0)
    transport = _OneMessage(message)
    transport.mark(data_key(SCENARIO, SENDER), alive=True)
    inbox = FrameInbox(transport, checker, data_key(SCENARIO, RECEIVER), reuse_ms=cfg.reuse_ms)
    dataset = SimpleNamespace(agent=lambda scenario, cav, stamp: receiver)
    fresh = _receive_frame(cfg, detector, dataset, Clock("frame"), checker, inbox, 0, STAMP, None)
    assert fresh["reused"] == {} and fresh["missing"] == [] and fresh["behind_ms"] == 0.0
    late = time.time_ns() - 80 * 10**6  # captured 80 ms ago: its 60 ms deadline has passed, nothing came
    stats = _receive_frame(cfg, detector, dataset, Clock("frame"), checker, inbox, 1, "000070", None, capture_ns=late)
    assert stats["senders_used"] == [SENDER] and stats["reused"] == {str(SENDER): 100.0}  # frame clock: 100 ms on
    assert stats["missing"] == [str(SENDER)] and stats["bytes"] == {} and stats["rejections"] == {}
    assert stats["behind_ms"] >= 80.0 and stats["latency_ms"]["wait"] < 50.0  # the deadline was past: no wait
    boxes = [json.loads((tmp_path / "predictions" / f"{s}.json").read_text()) for s in (STAMP, "000070")]
    assert boxes[0]["senders"] == boxes[1]["senders"] == [SENDER]
    assert boxes[0]["boxes"] == boxes[1]["boxes"] and len(boxes[1]["boxes"]) > 0  # the same map fused again
