"""Receiver real time (issue #20): the V2V receiver's own work per frame with 1-3 senders, stage by stage.

    .venv/bin/python bench/receiver.py --data /tmp/rx_data --fusions fcooper coff --threads 2

Each frame goes through the receiver node's own frame function (``coff.v2v.nodes._receive_frame``)
on a fake transport whose inbox already holds every sender's real signed message (the sender's
map from the same shipped detector, ``encode_message`` with the node's default encoding), checked
by a ``MessageChecker`` exactly as the node does (frame clock, calibrated value bound).  The
messages are there at capture, so nothing is waited for: ``own work`` is the receiver's work
alone, capture to boxes = own encode + decode/verify (after the encode; with --verify-in-worker
beside it, in the inbox's worker, and only what is left after the encode counts) + warp + fusion +
RPN + head + NMS.  The
columns are the node's ``latency_ms`` keys in stats.jsonl; the free-space defence runs after the
boxes and is shown apart (``defence``).  Medians and p90 over frames x repeats, the first frame of
each run discarded as warm-up.

A second table puts the same messages on the link model (coff.v2v.link.arrival_times, 27 Mbit/s by
default): every sender sends when its own encode is done (the receiver's median own encode: the
same network) and the table says when the messages arrive and how many make the receiver's
default deadline (capture + ReceiverConfig.budget_ms).
"""
from __future__ import annotations

import argparse
import os
import queue
import subprocess
import tempfile
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from tqdm import tqdm

from coff.data.opv2v import OPV2VDataset
from coff.fusion.defence import DefenceConfig
from coff.geometry.transforms import matrix_to_pose
from coff.model.detector import load_detector
from coff.v2v.checks import CheckConfig, MessageChecker, ReceiverSpec, feature_bound
from coff.v2v.keys import TrustStore, generate_private_key
from coff.v2v.link import LinkModel, arrival_times
from coff.v2v.message import DEFAULT_COMPRESSION, encode_message
from coff.v2v.share import (BROADCAST_ENCODING, BROADCAST_SELECT, BROADCAST_WEIGHTS, codec_name, compose,
                            sender_message)
from coff.v2v.nodes import FRAME_PERIOD_NS, Clock, FrameInbox, ReceiverConfig, _encode, _receive_frame
from coff.v2v.transport import Liveliness, Received, data_key

STAGES = ("encode", "decode_verify", "verify_after_encode", "warp", "fuse", "rpn_head", "nms", "own_work", "defence")
TITLES = ("own encode", "decode+verify (all)", "verify after encode", "warp", "fusion", "RPN+head", "NMS/decode",
          "**own work**", "defence")


class QueuedTransport(Liveliness):
    """What the receiver reads from a transport: an inbox queue and which senders are alive."""

    def __init__(self, keys: list[str]):
        super().__init__()
        self.inbox: queue.Queue[Received] = queue.Queue()
        for key in keys:
            self.mark(key, alive=True)


def _load(weights: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_detector(weights)


def _sender_maps(detector, frames) -> list[dict[int, torch.Tensor]]:
    """Every sender's own-frame map, once per frame (the senders' work, not the receiver's)."""
    with torch.inference_mode():
        return [{s.cav_id: _encode(detector, s.points) for s in f.senders} for f in frames]


def run(args, fusion: str, n_senders: int, detector, frames, maps, out: Path) -> dict[str, list[float]]:
    """One receiver over frames x repeats with ``n_senders`` senders; the latency_ms of each frame."""
    scenario, receiver_id = frames[0].scenario, frames[0].receiver.cav_id
    senders = [s.cav_id for s in frames[0].senders[:n_senders]]
    keys = {cav: generate_private_key() for cav in senders}
    with torch.inference_mode():
        bound = feature_bound(_encode(detector, f.receiver.points) for f in frames[:2])  # as the node calibrates
    checker = MessageChecker(TrustStore({c: k.public_key() for c, k in keys.items()}),
                             ReceiverSpec.of_detector(detector), CheckConfig(value_bound=bound))
    transport = QueuedTransport([data_key(scenario, c) for c in senders])
    inbox = FrameInbox(transport, checker, data_key(scenario, receiver_id))
    cfg = ReceiverConfig(data=args.data, split=args.split, scenario=scenario, cav=receiver_id, trust=".", out=str(out),
                         fusion=fusion, budget_ms=60_000.0, score_threshold=args.score_threshold,
                         defence=DefenceConfig(enabled=args.defence == "on"), parallel_verify=args.verify_in_worker)
    schedule = [(r, k) for r in range(args.repeats) for k in range(len(frames))]
    rows: dict[str, list] = {s: [] for s in STAGES + ("sizes",)}
    for index, (_, k) in enumerate(tqdm([(0, 0)] + schedule, desc=f"{fusion} {n_senders} sender(s)", leave=False)):
        frame = frames[k]
        stamp = f"{index:06d}"  # one frame name per pass, as a replay's timestamps
        for s in frame.senders:
            if s.cav_id in senders:
                data = encode_message(maps[k][s.cav_id], sender=s.cav_id, seq=index, gen_ns=index * FRAME_PERIOD_NS,
                                      scenario=scenario, frame=stamp, pose=matrix_to_pose(s.pose),
                                      grid=detector.cfg.grid, model=detector.model_id, encoding=args.encoding,
                                      compression=args.compression, private_key=keys[s.cav_id],
                                      codec=codec_name(detector), cells=args.message.cells)
                transport.inbox.put(Received(data_key(scenario, s.cav_id), data, 0))
        dataset = SimpleNamespace(agent=lambda *_: frame.receiver)
        stats = _receive_frame(cfg, detector, dataset, Clock("frame"), checker, inbox, index, stamp, None)
        if sorted(stats["senders_used"]) != sorted(senders):
            raise RuntimeError(f"frame {stamp}: fused {stats['senders_used']}, expected {senders}: {stats}")
        if index == 0:
            continue  # warm-up
        lat = stats["latency_ms"]
        for stage in STAGES[:-1]:
            value = lat[stage]
            rows[stage].append(sum(value.values()) if isinstance(value, dict) else value)
        rows["defence"].append(stats["defence"].get("ms", 0.0))
        rows["sizes"].append(list(stats["bytes"].values()))
    inbox.close()
    return rows


def link_row(rows: dict[str, list], link: LinkModel, budget_ms: float) -> str:
    """Bytes per message, median arrival (ms after capture) of each sender's message, how many are on time."""
    send_s = float(np.median(rows["encode"])) / 1e3
    arrivals = [[a for a in arrival_times(sizes, [send_s] * len(sizes), link)] for sizes in rows["sizes"]]
    arrived = [[a * 1e3 if a is not None else np.inf for a in frame] for frame in arrivals]
    median = np.median(np.asarray(arrived), axis=0)
    on_time = np.mean([sum(a <= budget_ms for a in frame) for frame in arrived])
    return (f"{np.mean([b for sizes in rows['sizes'] for b in sizes]):,.0f} | "
            + ", ".join(f"{m:.0f}" for m in median) + f" | {on_time:.1f} of {len(rows['sizes'][0])}")


def _cell(values: list[float]) -> str:
    return f"{np.median(values):.1f} / {np.percentile(values, 90):.1f}"


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
        return head.stdout.strip() + (" + uncommitted changes" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="OPV2V-layout root with >= 3 senders per frame")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the frames")
    parser.add_argument("--fusions", nargs="+", default=["fcooper", "coff"])
    parser.add_argument("--senders", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--weights", default=None, help="default: the shipped weights of each fusion (as the node)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--verify-in-worker", action="store_true",
                        help="decode + verify in the inbox's worker beside the own encode "
                             "(ReceiverConfig.parallel_verify)")
    parser.add_argument("--defence", choices=("on", "off"), default="on")
    parser.add_argument("--encoding", default=BROADCAST_ENCODING, help="the sender node's default")
    parser.add_argument("--compression", default=DEFAULT_COMPRESSION)
    parser.add_argument("--select", default=BROADCAST_SELECT, help="the sender node's default; all: every cell")
    parser.add_argument("--score-threshold", type=float, default=0.1)
    parser.add_argument("--link-mbps", type=float, default=27.0, help="the link model of the second table")
    args = parser.parse_args()
    args.message = sender_message(args.encoding, args.compression, args.select)
    torch.set_num_threads(args.threads)
    dataset = OPV2VDataset(args.data, args.split)
    scenario = dataset.scenarios()[0]
    frames = [dataset.frame(scenario, t) for t in dataset.timestamps(scenario)[:args.frames]]
    load = os.getloadavg()
    where = "in a worker beside" if args.verify_in_worker else "after"
    print(f"{len(frames)} frames of {scenario} x {args.repeats}, {len(frames[0].senders)} senders available, "
          f"torch {args.threads} threads, verify {where} the own encode, "
          f"message {args.message.name}, weights {args.weights or 'the node default of each fusion'}, "
          f"defence {args.defence}, commit {_commit()}")
    print(f"load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs\n")
    print("median / p90 ms per frame\n")
    print("| fusion | senders | " + " | ".join(TITLES) + " |")
    print("|---|---|" + "---|" * len(TITLES))
    link, budget_ms, links = LinkModel(rate_mbps=args.link_mbps), ReceiverConfig.budget_ms, []
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "predictions").mkdir()
        for fusion in args.fusions:
            detector = _load(args.weights or BROADCAST_WEIGHTS[fusion])
            maps = [{cav: compose(detector, fmap, args.message) for cav, fmap in agents.items()}  # what is sent
                    for agents in _sender_maps(detector, frames)]
            for n in args.senders:
                rows = run(args, fusion, n, detector, frames, maps, Path(tmp))
                print(f"| {fusion} | {n} | " + " | ".join(_cell(rows[s]) for s in STAGES) + " |", flush=True)
                links.append(f"| {fusion} | {n} | " + link_row(rows, link, budget_ms) + " |")
    print(f"\nOn one {link.rate_mbps:g} Mbit/s channel, sent at capture + own encode; deadline capture + "
          f"{budget_ms:g} ms\n")
    print("| fusion | senders | bytes/message (mean) | arrival ms after capture (median, per sender) | on time |")
    print("|---|---|---|---|---|")
    print("\n".join(links))
    load = os.getloadavg()
    print(f"\nload average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
