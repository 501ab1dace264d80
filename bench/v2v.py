"""V2V benchmark: bytes per message per encoding, reconstruction error, detection agreement with
dense fp32, and per-frame latency (capture -> boxes, excluding waiting) for 1-3 senders.

    .venv/bin/python bench/v2v.py --data data/v2v3 --frames 4

Latency uses the receiver node's own definition (coff/v2v/nodes.py): max(own encode, max over
senders of sender encode + Zenoh loopback transport) + decode/verify of all + warp/fuse + head.
Senders run one after another here (2 shared cores), each sender's encode is timed alone.
"""
from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch

from coff.data.opv2v import OPV2VDataset
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import decode_heads, fuse_maps
from coff.geometry.transforms import matrix_to_pose, pose_to_matrix, sender_to_receiver
from coff.model.detector import load_detector
from coff.v2v.checks import CheckConfig, MessageChecker, ReceiverSpec, feature_bound
from coff.v2v.keys import TrustStore, generate_private_key
from coff.v2v.message import COMPRESSIONS, ENCODINGS, decode_message, encode_message
from coff.v2v.transport import Transport

LINK_BUDGET_BYTES = 337_500  # 27 Mbit/s at 10 Hz


def _encode(detector, points):
    with torch.no_grad():
        return detector.encode(torch.from_numpy(points))


def _detect(detector, own, maps, transforms, cfg, threshold):
    with torch.no_grad():
        fused, _ = fuse_maps(own, maps, transforms, detector.cfg.grid, "coff", cfg)
        return decode_heads(detector, detector.head(fused[None]), cfg, threshold)[0]


def _agreement(ref, got, top: int = 20) -> tuple[float, float]:
    """Share of the top reference boxes matched within 0.1 m, and max score difference of those."""
    if len(ref) == 0:
        return float("nan"), float("nan")
    idx = np.argsort(-ref.scores)[:top]
    if len(got) == 0:
        return 0.0, float("nan")
    dist = np.linalg.norm(ref.boxes[idx, None, :2] - got.boxes[None, :, :2], axis=-1)
    matched = dist.min(axis=1) < 0.1
    return float(matched.mean()), float(np.abs(ref.scores[idx] - got.scores[dist.argmin(axis=1)]).max())


def bench_encodings(detector, frames, key, threshold):
    cfg = FusionConfig()
    rows = {}
    for frame in frames:
        own = _encode(detector, frame.receiver.points)
        sender_maps = [_encode(detector, s.points) for s in frame.senders]
        transforms = [sender_to_receiver(s.pose, frame.receiver.pose) for s in frame.senders]
        ref = _detect(detector, own, sender_maps, transforms, cfg, threshold)
        for enc in ENCODINGS:
            for comp in COMPRESSIONS:
                sizes, errs, decoded = [], [], []
                t0 = time.perf_counter()
                for s, fmap in zip(frame.senders, sender_maps):
                    data = encode_message(fmap, sender=s.cav_id, seq=0, gen_ns=0, scenario="b", frame="0",
                                          pose=matrix_to_pose(s.pose), grid=detector.cfg.grid, model=detector.model_id,
                                          encoding=enc, compression=comp, private_key=key)
                    _, back = decode_message(data, key.public_key())
                    sizes.append(len(data))
                    ref_np = fmap.numpy()
                    errs.append(np.abs(back - ref_np).max() / max(np.abs(ref_np).max(), 1e-12))
                    decoded.append(torch.from_numpy(back))
                codec_ms = (time.perf_counter() - t0) * 1e3 / len(sender_maps)
                got = _detect(detector, own, decoded, transforms, cfg, threshold) if comp == "zstd" else None
                match, dscore = _agreement(ref, got) if got is not None else (float("nan"), float("nan"))
                row = rows.setdefault((enc, comp), {"bytes": [], "err": [], "match": [], "dscore": [], "ms": []})
                row["bytes"] += sizes
                row["err"] += errs
                row["match"].append(match)
                row["dscore"].append(dscore)
                row["ms"].append(codec_ms)
    print("| encoding | compression | bytes/message (mean, max) | fits 337.5 kB | max rel. error | "
          "top-20 boxes matched | max score diff | encode+decode ms |")
    print("|---|---|---|---|---|---|---|---|")
    for (enc, comp), r in rows.items():
        fits = "yes" if max(r["bytes"]) <= LINK_BUDGET_BYTES else "no"
        match = f"{np.nanmean(r['match']):.3f}" if comp == "zstd" else "-"
        dscore = f"{np.nanmax(r['dscore']):.2e}" if comp == "zstd" else "-"
        print(f"| {enc} | {comp} | {np.mean(r['bytes']):,.0f}, {max(r['bytes']):,} | {fits} | "
              f"{max(r['err']):.2e} | {match} | {dscore} | {np.mean(r['ms']):.1f} |")


def bench_latency(detector, frames, key, n_senders: int, encoding: str, threshold: float, port: int):
    cfg = FusionConfig()
    trust = TrustStore({s.cav_id: key.public_key() for f in frames for s in f.senders})
    receiver_tx = Transport(listen=[f"tcp/127.0.0.1:{port}"])
    sender_tx = Transport(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        receiver_tx.subscribe("bench/**")
        pub = sender_tx.publisher("bench/1")
        sender_tx.wait_for_subscriber(pub, 10)
        bound = feature_bound([_encode(detector, frames[0].receiver.points)])
        checker = MessageChecker(trust, ReceiverSpec.of_detector(detector), CheckConfig(value_bound=bound * 10, window_ms=10_000))  # senders run in turn here
        totals = []
        for frame in frames:
            t = time.perf_counter()
            own = _encode(detector, frame.receiver.points)
            own_ms = (time.perf_counter() - t) * 1e3
            arrivals, items = [], []
            for s in frame.senders[:n_senders]:
                t = time.perf_counter()
                data = encode_message(_encode(detector, s.points), sender=s.cav_id, seq=len(totals), gen_ns=time.time_ns(),
                                      scenario="b", frame=frame.timestamp, pose=matrix_to_pose(s.pose),
                                      grid=detector.cfg.grid, model=detector.model_id, encoding=encoding,
                                      private_key=key)
                enc_ms = (time.perf_counter() - t) * 1e3
                sent = time.perf_counter()
                pub.put(data)
                item = receiver_tx.inbox.get(timeout=10)
                arrivals.append(enc_ms + (time.perf_counter() - sent) * 1e3)
                items.append(item)
            t = time.perf_counter()
            accepted = [checker.check(i.data, time.time_ns(), frame.receiver.pose) for i in items]
            maps = [torch.from_numpy(a.features) for a in accepted]
            transforms = [sender_to_receiver(pose_to_matrix(a.header.pose), frame.receiver.pose) for a in accepted]
            verify_ms = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            _detect(detector, own, maps, transforms, cfg, threshold)
            fuse_head_ms = (time.perf_counter() - t) * 1e3
            totals.append(max(own_ms, max(arrivals)) + verify_ms + fuse_head_ms)
        return float(np.median(totals)), float(np.percentile(totals, 95))
    finally:
        sender_tx.close()
        receiver_tx.close()
        while not receiver_tx.inbox.empty():
            receiver_tx.inbox.get_nowait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="OPV2V-layout root with >= 3 senders per frame")
    parser.add_argument("--split", default="test")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--weights", default="default")
    parser.add_argument("--score-threshold", type=float, default=0.1)
    parser.add_argument("--latency-encoding", default="sparse16")
    parser.add_argument("--port", type=int, default=17461)
    args = parser.parse_args()
    torch.set_num_threads(2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        detector = load_detector(args.weights)
    dataset = OPV2VDataset(args.data, args.split)
    scenario = dataset.scenarios()[0]
    frames = [dataset.frame(scenario, t) for t in dataset.timestamps(scenario)[:args.frames]]
    key = generate_private_key()
    print(f"model {detector.model_id}, {len(frames)} frames of {scenario}, {len(frames[0].senders)} senders each\n")
    bench_encodings(detector, frames, key, args.score_threshold)
    print(f"\n| senders | latency median ms | p95 ms |  ({args.latency_encoding}+zstd)\n|---|---|---|")
    for k in range(1, min(3, len(frames[0].senders)) + 1):
        median, p95 = bench_latency(detector, frames, key, k, args.latency_encoding, args.score_threshold, args.port + k)
        print(f"| {k} | {median:.0f} | {p95:.0f} |")


if __name__ == "__main__":
    main()
