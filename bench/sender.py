"""Sender real time (issue #27): a V2V sender's work per frame, capture to signed message, stage by stage.

After ``make demo`` (which makes .venv), on an idle machine; the data is the ``make bench`` set::

    .venv/bin/coff simulate --scenario mix --lidar vlp16 --senders 3 --scenarios 3 --frames 3 --split test \\
        --seed 7 --out bench_data
    .venv/bin/python bench/sender.py --data bench_data --split test --fusions fcooper coff --threads 2 \\
        --backend compare --grid 360

Target (issue #27: idle machine, 2 threads, 360-degree grid, the sender node's default message): a
sender's work per frame, capture to signed message, <= 35 ms (median; p90 shown beside it).

Every sender cloud of the first scenario's frames (each sender of each frame, x ``--repeats``) goes
through the three calls of the sender node's loop (``coff.v2v.nodes.run_sender``), timed as the node
times ``encode_us`` plus the signature:

    encode      ``_encode``: voxelise, pillar net, extractor (the shared map)
    selection   the cells near the sender's own detections (``coff.v2v.share.compose``: one head pass,
                threshold, dilation, mask), = compose minus its codec call
    codec       the wire codec's ``compress_map`` of the kept cells (weights with ``wire_channels``; 0 without)
    serialise   ``encode_message`` without its signature: sparse8 quantisation, zstd, header
    sign        the ECDSA P-256 signature (``private_key.sign``, timed through a proxy key)
    total       capture (points in hand) to the signed bytes: what a sender needs per 100 ms frame

``dense parts`` = extractor + codec + selection (the network's parts; a runtime runs the extractor and
the selection's head, the codec of the kept cells stays in torch; the selection's mask and dilation
included).  ``--backend`` as in bench/receiver.py: one backend, or ``compare`` = eager torch
and the fastest installed runtime interleaved message by message (the order alternates), with a table
of ``torch median / backend median``.  The first message of each backend (the runtime's export or
cache load) is discarded.  ``--grid 360`` widens weights trained on the front grid to the 360-degree
grid (no change for weights already on it); the output names the grid that ran.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from receiver import (DenseTimer, add_backend_arguments, _commit, _load, bench_backends,  # noqa: E402  (bench/receiver.py)
                      grid_name)

from coff.data.opv2v import OPV2VDataset  # noqa: E402
from coff.geometry.transforms import matrix_to_pose  # noqa: E402
from coff.model.export import warm_up_calls  # noqa: E402
from coff.model.runtime import backend_of, keep_freed_memory  # noqa: E402
from coff.v2v.keys import generate_private_key  # noqa: E402
from coff.v2v.message import DEFAULT_COMPRESSION, encode_message  # noqa: E402
from coff.v2v.nodes import _encode  # noqa: E402
from coff.v2v.share import (BROADCAST_ENCODING, BROADCAST_SELECT, BROADCAST_WEIGHTS, codec_name,  # noqa: E402
                            compose, sender_message)

STAGES = ("encode", "selection", "codec", "serialise", "sign", "total", "dense")
TITLES = ("encode", "selection", "codec", "serialise", "sign", "**capture to signed message**", "dense parts")
TARGET_MS = 35.0  # issue #27: capture to signed message, median
TARGET_P90 = 1.2  # as the receiver's: p90 <= 1.2 x median


class TimedKey:
    """A private key whose ``sign`` is timed (``encode_message`` only calls ``sign``)."""

    def __init__(self, key):
        self.key, self.seconds = key, 0.0

    def sign(self, data, algorithm):
        t0 = time.perf_counter()
        try:
            return self.key.sign(data, algorithm)
        finally:
            self.seconds += time.perf_counter() - t0

    def public_key(self):
        return self.key.public_key()


def send_one(detector, timer: DenseTimer, key: TimedKey, agent, seq: int, scenario: str, stamp: str, args) -> dict:
    """One sender frame as ``run_sender`` does it; the stage times (ms) and the message size."""
    message = args.message
    timer.take()
    key.seconds = 0.0
    t0 = time.perf_counter()
    fmap = _encode(detector, agent.points)  # (C, H, W); _encode and compose run under no_grad, as in the node
    t1 = time.perf_counter()
    payload = compose(detector, fmap, message)
    t2 = time.perf_counter()
    data = encode_message(payload, sender=agent.cav_id, seq=seq, gen_ns=time.time_ns(), scenario=scenario, frame=stamp,
                          pose=matrix_to_pose(agent.pose), grid=detector.cfg.grid, model=detector.model_id,
                          encoding=args.encoding, compression=args.compression, codec=codec_name(detector),
                          cells=message.cells, private_key=key, encode_us=int((t2 - t0) * 1e6))
    t3 = time.perf_counter()
    parts = timer.take()
    codec_s, sign_s = parts.get("compress", 0.0), key.seconds
    ms = {"encode": t1 - t0, "selection": t2 - t1 - codec_s, "codec": codec_s, "serialise": t3 - t2 - sign_s,
          "sign": sign_s, "total": t3 - t0}
    ms["dense"] = parts.get("extractor", 0.0) + codec_s + ms["selection"]
    return {**{k: v * 1e3 for k, v in ms.items()}, "bytes": len(data)}


def _cell(values: list[float]) -> str:
    return f"{np.median(values):.1f} / {np.percentile(values, 90):.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="OPV2V-layout root")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the frames")
    parser.add_argument("--fusions", nargs="+", default=["fcooper", "coff"],
                        help="whose shipped weights the sender runs (the node's --fusion)")
    parser.add_argument("--weights", default=None, help="default: the shipped weights of each fusion (as the node)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--encoding", default=BROADCAST_ENCODING, help="the sender node's default")
    parser.add_argument("--compression", default=DEFAULT_COMPRESSION)
    parser.add_argument("--select", default=BROADCAST_SELECT, help="the sender node's default; all: every cell")
    add_backend_arguments(parser)
    args = parser.parse_args()
    args.message = sender_message(args.encoding, args.compression, args.select)
    torch.set_num_threads(args.threads)
    if args.malloc == "tuned":
        keep_freed_memory()
    backends = bench_backends(args.backend, args.precision)
    dataset = OPV2VDataset(args.data, args.split)
    scenario = dataset.scenarios()[0]
    frames = [dataset.frame(scenario, t) for t in dataset.timestamps(scenario)[:args.frames]]
    agents = [(f.timestamp, s) for f in frames for s in f.senders]
    load = os.getloadavg()
    print(f"{len(frames)} frames of {scenario}, {len(agents)} sender clouds x {args.repeats}, torch {args.threads} "
          f"threads, message {args.message.name}, weights {args.weights or 'the node default of each fusion'}, "
          f"backend {args.backend} ({', '.join(backends)}), malloc {args.malloc}, commit {_commit()}")
    print(f"load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs\n")
    print("median / p90 ms per sender frame; dense parts = extractor + codec + selection\n")
    print("| fusion | backend | " + " | ".join(TITLES) + " | bytes/message (mean) |")
    print("|---|---|" + "---|" * (len(TITLES) + 1))
    results, grids = {}, {}
    for fusion in args.fusions:
        detectors = {}
        for backend in backends:
            detector = _load(args.weights or BROADCAST_WEIGHTS[fusion], backend, args.grid)
            detectors[backend_of(detector)] = (detector, DenseTimer(detector), TimedKey(generate_private_key()))
        grids[fusion] = grid_name(next(iter(detectors.values()))[0])
        rows = results[fusion] = {b: {s: [] for s in STAGES + ("bytes",)} for b in detectors}
        order = list(detectors)
        warmup = [agents[k % len(agents)] for k in range(warm_up_calls(args.precision))]  # untimed
        schedule = warmup + [a for _ in range(args.repeats) for a in agents]
        for index, (stamp, agent) in enumerate(tqdm(schedule, desc=f"{fusion} senders", leave=False)):
            for backend in (order if index % 2 == 0 else order[::-1]):  # alternate who runs first
                detector, timer, key = detectors[backend]
                got = send_one(detector, timer, key, agent, index, scenario, stamp, args)
                if index < len(warmup):
                    continue
                for k, v in got.items():
                    rows[backend][k].append(v)
        for backend, got in rows.items():
            print(f"| {fusion} | {backend} | " + " | ".join(_cell(got[s]) for s in STAGES)
                  + f" | {np.mean(got['bytes']):,.0f} |", flush=True)
    print("\ngrid of the weights: " + "; ".join(f"{f}: {g}" for f, g in grids.items()))
    if "torch" in backends and len(backends) > 1:
        print("\nHow many times faster than eager torch in the same run (torch median / backend median)\n")
        print("| fusion | backend | " + " | ".join(TITLES) + " |")
        print("|---|---|" + "---|" * len(TITLES))
        for fusion, rows in results.items():
            for backend, got in rows.items():
                if backend != "torch":
                    print(f"| {fusion} | {backend} | " + " | ".join(
                        f"{np.median(rows['torch'][s]) / max(np.median(got[s]), 1e-9):.2f}x" for s in STAGES) + " |")
    print(f"\nTarget (issue #27; idle machine, 2 threads, 360-degree grid, default message; this run: {args.threads} "
          f"threads, {'; '.join(sorted(set(grids.values())))}, message {args.message.name})\n")
    print(f"| fusion | backend | capture to signed message, median (<= {TARGET_MS:g} ms) | p90 / median "
          f"(<= {TARGET_P90:g}) |")
    print("|---|---|---|---|")
    for fusion, rows in results.items():
        for backend, got in rows.items():
            median = float(np.median(got["total"]))
            spread = float(np.percentile(got["total"], 90)) / median
            print(f"| {fusion} | {backend} | {median:.1f} ms {'ok' if median <= TARGET_MS else '**MISSED**'} | "
                  f"{spread:.2f} {'ok' if spread <= TARGET_P90 else '**MISSED**'} |")
    load = os.getloadavg()
    print(f"\nload average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
