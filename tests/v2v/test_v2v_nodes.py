"""Real processes on loopback: a receiver and two senders over Zenoh, against the offline pipeline."""
import json
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from coff.fusion.defence import DefenceConfig, filter_detections
from coff.cli import main as coff_main
from coff.data.opv2v import OPV2VDataset
from coff.fusion.config import FusionConfig
from coff.eval.encoding import encode_frame
from coff.fusion.pipeline import decode_heads, detect_frame, fuse_maps
from coff.model.detector import load_detector
from coff.v2v.keys import generate_keys
from coff.v2v.share import BROADCAST_ENCODING, BROADCAST_SELECT, BROADCAST_WEIGHTS

ROOT = Path(__file__).resolve().parents[2]
SCORE_THRESHOLD = 0.01  # low enough that the (possibly untrained) detector returns boxes


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("v2v")
    data = base / "sim"
    assert coff_main(["simulate", "--scenario", "multilane", "--lidar", "vlp16", "--senders", "2", "--scenarios", "1",
                      "--frames", "3", "--split", "test", "--seed", "5", "--max-distance", "40", "--out", str(data)]) == 0
    dataset = OPV2VDataset(data, "test")
    scenario = dataset.scenarios()[0]
    cavs = dataset.cav_ids(scenario)
    generate_keys(cavs, base / "keys")
    return {"base": base, "data": data, "dataset": dataset, "scenario": scenario, "cavs": cavs}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _node(world, role: str, cav: int, port: int, *extra: str, log: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", "coff.cli", "node", role, "--data", str(world["data"]), "--split", "test",
            "--scenario", world["scenario"], "--cav", str(cav), "--clock", "frame"]
    if role == "sender":
        args += ["--key", str(world["base"] / "keys" / f"{cav}.key"), "--connect", f"tcp/127.0.0.1:{port}"]
    else:
        args += ["--trust", str(world["base"] / "keys" / "trust"), "--listen", f"tcp/127.0.0.1:{port}"]
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(args + list(extra), cwd=ROOT, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)


def _finish(procs, timeout=240):
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(timeout=max(1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("a node did not finish in time")


def _offline(world, stamp: str, senders: list[int], defence: bool = False, message: str = ""):
    """Offline CoFF on the same agents: the codec in memory, or what ``message`` (a spec) carries."""
    frame = world["dataset"].frame(world["scenario"], stamp)
    by_id = {a.cav_id: a for a in frame.agents}
    frame.agents = [by_id[world["cavs"][0]]] + [by_id[s] for s in senders]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        detector = load_detector(BROADCAST_WEIGHTS["coff"])  # what the nodes run by default for --fusion coff
    cfg = FusionConfig(align="features")
    if message:
        encoded = encode_frame(detector, frame, list(range(1, len(frame.agents))), cfg, message)
        fused, _ = fuse_maps(encoded.maps[0], list(encoded.received_maps()), encoded.transforms, detector.cfg.grid, "coff", cfg)
        dets = decode_heads(detector, detector.head(fused[None]), cfg, SCORE_THRESHOLD)[0]
    else:
        dets = detect_frame(detector, frame, "coff", cfg, score_threshold=SCORE_THRESHOLD)
    return filter_detections(dets, frame.agents[0].points, DefenceConfig())[0] if defence else dets


def _paired(boxes, scores, ref_boxes):
    """``boxes`` / ``scores`` reordered to pair each reference box with its nearest box, one to one.
    (Sorting both by score would not do: hundreds of low-score boxes tie at JSON's 5 decimals.)"""
    nearest = np.linalg.norm(ref_boxes[:, None, :3] - boxes[None, :, :3], axis=-1).argmin(axis=1)
    assert len(set(nearest.tolist())) == len(ref_boxes), "two reference boxes share their nearest box"
    return boxes[nearest], scores[nearest]


def test_two_senders_lossless_match_offline(world):
    out, port = world["base"] / "lossless", _free_port()
    receiver_id, senders = world["cavs"][0], world["cavs"][1:3]
    # the defence off: this compares the wire with offline fusion, box for box; behind the link model
    # (27 Mbit/s, 20 ms) with a long deadline, every message still arrives in time
    recv = _node(world, "receiver", receiver_id, port, "--out", str(out), "--frames", "2", "--fusion", "coff",
                 "--budget-ms", "60000", "--wait-senders", "2", "--score-threshold", str(SCORE_THRESHOLD),
                 "--defence", "off", "--link-mbps", "27", "--link-delay-ms", "20",
                 log=world["base"] / "recv_lossless.log")
    sends = [_node(world, "sender", s, port, "--frames", "2", "--encoding", "dense32", "--compression", "zstd",
                   "--select", "all", log=world["base"] / f"send_{s}.log") for s in senders]
    _finish([recv] + sends)
    assert recv.returncode == 0, (world["base"] / "recv_lossless.log").read_text()[-3000:]
    stats = [json.loads(line) for line in (out / "stats.jsonl").read_text().splitlines()]
    assert [s["senders_used"] for s in stats] == [senders, senders]
    assert all(s["rejections"] == {} and set(s["bytes"]) == {str(i) for i in senders} for s in stats)
    assert all(s["late"] == [] and s["lost"] == [] and s["link_bytes"] == sum(s["bytes"].values()) for s in stats)
    for s in stats:  # each message spent at least its airtime and the delay on the modelled link
        for sid, size in s["bytes"].items():
            assert s["latency_ms"]["transport"][sid] >= size * 8 / 27e3 + 20.0
    for s in stats:
        pred = json.loads((out / "predictions" / f"{s['frame']}.json").read_text())
        ref = _offline(world, s["frame"], senders)
        assert len(pred["scores"]) == len(ref) > 0
        ref_boxes, ref_scores = ref.boxes, ref.scores
        got_boxes, got_scores = _paired(np.array(pred["boxes"]), np.array(pred["scores"]), ref_boxes)
        np.testing.assert_allclose(got_scores, ref_scores, atol=2e-5)  # JSON keeps 5 decimals
        np.testing.assert_allclose(got_boxes, ref_boxes, atol=2e-4)  # and 4 for boxes


def test_killed_sender_receiver_goes_on_lossy_within_tolerance(world):
    out, port = world["base"] / "killed", _free_port()
    receiver_id, (steady, doomed) = world["cavs"][0], world["cavs"][1:3]
    recv_log = world["base"] / "recv_killed.log"
    recv = _node(world, "receiver", receiver_id, port, "--out", str(out), "--frames", "3", "--fusion", "coff",
                 "--budget-ms", "60000", "--wait-senders", "2", "--score-threshold", str(SCORE_THRESHOLD),
                 log=recv_log)
    keep = _node(world, "sender", steady, port, "--frames", "3", log=world["base"] / "send_steady.log")  # the default message
    doomed_log = world["base"] / "send_doomed.log"
    # one frame per 20 s: it is surely between frames when the receiver has finished frame 0, even on a
    # loaded machine (at 3 s a busy CI box let frame 1 slip out before the kill)
    kill = _node(world, "sender", doomed, port, "--frames", "3", "--rate", "0.05", log=doomed_log)
    stats_path, deadline = out / "stats.jsonl", time.monotonic() + 180
    while not (stats_path.is_file() and stats_path.read_text().count("\n") >= 1) and time.monotonic() < deadline:
        time.sleep(0.05)
    kill.send_signal(signal.SIGKILL)  # mid-run, no goodbye: the OS closes its socket
    kill.wait()
    assert sum(line.startswith("published ") for line in doomed_log.read_text().splitlines()) == 1
    _finish([recv, keep])
    assert recv.returncode == 0, recv_log.read_text()[-3000:]
    stats = [json.loads(line) for line in (out / "stats.jsonl").read_text().splitlines()]
    assert len(stats) == 3 and all((out / "predictions" / f"{s['frame']}.json").is_file() for s in stats)
    assert [s["senders_used"] for s in stats] == [[steady, doomed], [steady], [steady]]
    assert [s["missing"] for s in stats] == [[], [str(doomed)], [str(doomed)]]  # dead: missing from then on
    # the defence is on: no message is rejected; boxes the receiver's rays see through may be removed
    assert all(set(s["rejections"]) <= {"implausible_boxes"} and s["defence"]["removed_boxes"] >= 0 for s in stats)
    assert "went away" in recv_log.read_text()
    # the default broadcast message (selected cells, int8 code) vs the same message's round trip offline,
    # on the frames fused with the steady sender alone; it is small
    assert all(s["bytes"][str(steady)] < 37_500 for s in stats)
    for s in stats[1:]:
        pred = json.loads((out / "predictions" / f"{s['frame']}.json").read_text())
        ref = _offline(world, s["frame"], [steady], defence=True,
                       message=f"{BROADCAST_ENCODING},select={BROADCAST_SELECT}")
        got = np.array(pred["boxes"]).reshape(-1, 7)
        top = np.argsort(-ref.scores)[:20]  # the strongest boxes; the weakest can swap at max_boxes
        dist = np.linalg.norm(got[None, :, :2] - ref.boxes[top, None, :2], axis=-1)
        assert (dist.min(axis=1) < 0.05).all()
        nearest = np.array(pred["scores"])[dist.argmin(axis=1)]
        np.testing.assert_allclose(nearest, ref.scores[top], atol=1e-3)


# ------------------------------------------------------------------ the receiver's work, no network

def _tiny_receiver(tmp_path, defence: bool):
    import torch

    from coff.geometry.grid import BEVGrid
    from coff.model.config import ModelConfig
    from coff.model.detector import CooperativeDetector
    from coff.v2v.nodes import ReceiverConfig

    torch.manual_seed(0)
    grid = BEVGrid(x_range=(0.0, 25.6), y_range=(-12.8, 12.8), z_range=(-3.0, 1.0), cell=0.8, stride=2)
    detector = CooperativeDetector(ModelConfig(grid=grid, pfn_channels=8, block1_channels=16, block1_layers=1,
                                               block2_channels=16, block2_layers=1, channels=32)).eval()
    cfg = ReceiverConfig(data=str(tmp_path), split="test", scenario="s", cav=1, trust=str(tmp_path), out=str(tmp_path),
                         fusion="coff", score_threshold=0.005, defence=DefenceConfig(enabled=defence))
    return detector, cfg


def _cars(seed: int, offset) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cars = [rng.uniform(-1, 1, (80, 3)) * (2.1, 0.9, 0.7) + (x, y, -0.9) for x, y in ((8, -3), (15, 4), (20, -6))]
    xyz = np.concatenate(cars) - np.asarray(offset)
    return np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32)


@pytest.mark.parametrize("defence", [True, False])
def test_fuse_detect_warps_once_drops_a_dense_sender_and_matches_offline(tmp_path, one_thread, defence):
    from types import SimpleNamespace

    import torch

    from coff.fusion.pipeline import fuse_maps
    from coff.fusion.warp import coverage_masks
    from coff.geometry.transforms import pose_to_matrix, sender_to_receiver
    from coff.v2v.nodes import _fuse_detect

    detector, cfg = _tiny_receiver(tmp_path, defence)
    poses = {11: (6.0, 2.0, 0.0, 0.0, 15.0, 0.0), 12: (-4.0, -1.0, 0.0, 0.0, -20.0, 0.0)}
    with torch.no_grad():
        own = detector.encode(torch.from_numpy(_cars(0, (0, 0, 0))))
        honest = detector.encode(torch.from_numpy(_cars(1, poses[11][:3]))).numpy()
    dense = np.full_like(honest, 0.5)  # non-zero in every cell: no LiDAR scan looks like this
    accepted = [SimpleNamespace(header=SimpleNamespace(sender=s, pose=poses[s]), features=f)
                for s, f in ((11, honest), (12, dense))]
    result = _fuse_detect(cfg, detector, own, accepted, np.eye(4))
    kept = [11] if defence else [11, 12]
    assert [a.header.sender for a in result.accepted] == kept
    assert dict(result.implausible) == ({"implausible_dense": 1} if defence else {})
    T = [sender_to_receiver(pose_to_matrix(list(poses[s])), np.eye(4)) for s in kept]
    np.testing.assert_array_equal(np.stack(result.coverage), coverage_masks(T, detector.cfg.grid))
    with torch.no_grad():
        maps = [torch.from_numpy({11: honest, 12: dense}[s]) for s in kept]
        fused, _ = fuse_maps(own, maps, T, detector.cfg.grid, "coff", cfg.fusion_cfg)
        expected = decode_heads(detector, detector.head(fused[None]), cfg.fusion_cfg, cfg.score_threshold)[0]
    assert len(expected) > 0
    np.testing.assert_array_equal(result.detections.boxes, expected.boxes)  # the same work, bit for bit
    np.testing.assert_array_equal(result.detections.scores, expected.scores)
    assert set(result.seconds) == {"warp", "fuse", "rpn_head", "nms"} and result.method == "coff"
