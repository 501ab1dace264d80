"""The V2V runtime end to end on loopback (issues #20, #27): a receiver and N senders as separate processes.

After ``make demo`` (which makes .venv), on an idle machine; the data is docs/benchmarks.md's ``data/loopback``::

    .venv/bin/coff simulate --scenario multilane --lidar vlp16 --senders 3 --scenarios 1 --frames 60 --split test \\
        --seed 5 --out data/loopback60
    .venv/bin/python bench/loopback.py --data data/loopback60 --split test --senders 1 3 --link-mbps 27 \\
        --backend compare --precision int8

(59 frames after the first, so one frame is 1.7 % of the share: 95 % allows two frames without the sender's
map for it.  The first frame waits for the senders' start and is left out.  The senders are the cavs that stay
nearest to the receiver over the replay: in this scene the farthest drives out of the 70 m range.)

Targets (issue #27: the fleet at 10 Hz wall clock, a receiver and one sender, each its own process on
the 2 cores): >= 95 % of frames fused with the sender's map for that frame, and none refused as stale;
three senders are reported too.  The last table prints them per fleet and backend.  Every captured frame
counts: one the receiver skipped to keep up with its clock, one fused with an earlier map of the sender
(``reused``: it had none for this frame by the deadline) and one detected ego-only all miss the target;
the share fused with any map of the sender (this frame's or a reused one) is printed beside it, as reported.

``--backend`` is passed to every node (``coff node ... --backend``); ``compare`` runs each fleet twice,
with the fastest installed runtime and then with eager torch (one after the other: the processes share
the cores).  Before a fleet with a runtime starts, this process exports the graphs of the nodes' weights
into the runtime cache (``coff.model.runtime.cache_dir``), so the nodes' first frames load them instead of
exporting on the 10 Hz clock.  With ``--precision int8`` each node also calibrates its int8 graphs on its own
first 8 frames before its replay starts (``coff.v2v.nodes.calibrate_int8``); a later run loads them.

Every vehicle is its own `coff node` process (N + 1 processes sharing this machine's cores), senders
replay at 10 Hz on the wall clock with their default message, the receiver replays at ``--rate``
(default 10 Hz; 0: back to back), skipping a frame when the next one is captured already, and fuses what
arrives by its deadline (capture + --budget-ms) behind the link model, or a sender's newest earlier map
(the receiver's --reuse-ms).  From the receiver's stats.jsonl it prints, over the frames it processed,
capture-to-boxes (``end_to_end``: the later of its own encode and the last used message's arrival,
plus its checks, warp, fusion, RPN and NMS), its own work, how long each frame waited, how many frames
were skipped, how many messages were late or lost and how many earlier maps were reused.  Extra node
flags go after ``--`` (e.g. ``-- --select all --encoding sparse16``, sent to every sender).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from coff.data.opv2v import OPV2VDataset
from coff.model.runtime import BACKENDS, PRECISIONS, resolve_backend

COFF = [sys.executable, "-m", "coff.cli"]
TARGET_FUSED = 0.95  # issue #27: share of frames fused with the sender (one sender)
TARGET_STALE = 0  # ... and none refused as stale


def _stats(rows: list[dict], key: str) -> str:
    values = np.asarray([r["latency_ms"][key] for r in rows], dtype=float)
    return f"{np.median(values):.1f} / {np.percentile(values, 90):.1f} / {values.max():.1f}"


def fleet_backends(choice: str) -> list[str]:
    """The backends the fleets run: ``compare`` = the fastest installed runtime, then eager torch."""
    if choice != "compare":
        return [choice]
    fastest = resolve_backend("auto")  # warns once when no runtime imports: then torch alone
    return ["torch"] if fastest == "torch" else [fastest, "torch"]


def prewarm(args, dataset, scenario: str, cav: int, backend: str) -> str:
    """Export (or load) the nodes' graphs into the runtime cache before the 10 Hz clock starts; the grid in words."""
    import torch

    from coff.model.detector import load_detector
    from coff.v2v.nodes import _encode
    from coff.v2v.message import DEFAULT_COMPRESSION
    from coff.v2v.share import BROADCAST_ENCODING, BROADCAST_SELECT, BROADCAST_WEIGHTS, compose, sender_message

    torch.set_num_threads(1)  # as the nodes (OMP_NUM_THREADS=1); the cache key does not depend on it
    from coff.model.runtime import accelerate

    detector = accelerate(load_detector(BROADCAST_WEIGHTS[args.fusion], backend="torch"), backend,
                          precision=args.precision)  # choices of "auto" are timed here, before the clock starts
    points = dataset.agent(scenario, cav, dataset.timestamps(scenario)[0]).points
    with torch.no_grad():
        fmap = _encode(detector, points)
        compose(detector, fmap, sender_message(BROADCAST_ENCODING, DEFAULT_COMPRESSION, BROADCAST_SELECT))
        detector.head(fmap[None])
    g = detector.cfg.grid
    return f"{'360-degree' if g.x_range[0] < 0 else 'front'} x [{g.x_range[0]:g}, {g.x_range[1]:g}] m"


def fleet(dataset, scenario: str, n_senders: int) -> list[int]:
    """The receiver (the first cav) and the ``n_senders`` cavs that stay nearest to it over the replay: a sender
    that drives out of the communication range (CheckConfig.max_range_m) would be refused, not late."""
    receiver, *others = dataset.cav_ids(scenario)
    stamps = dataset.timestamps(scenario)
    farthest = dict.fromkeys(others, 0.0)
    for stamp in stamps[::max(1, len(stamps) // 10)]:
        rx = dataset.agent(scenario, receiver, stamp).pose[:2, 3]
        for cav in others:
            gap = float(np.linalg.norm(dataset.agent(scenario, cav, stamp).pose[:2, 3] - rx))
            farthest[cav] = max(farthest[cav], gap)
    return [receiver, *sorted(others, key=farthest.get)[:n_senders]]


def run_fleet(args, dataset, scenario: str, n_senders: int, backend: str) -> tuple[list[dict], list[int]]:
    """One receiver and ``n_senders`` senders, each a `coff node` process; the receiver's stats.jsonl rows
    (after the first; skipped frames included) and the senders' cav ids."""
    cavs = fleet(dataset, scenario, n_senders)
    frames = ["--frames", str(args.frames)] if args.frames else []
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run(COFF + ["keys", "gen", "--ids", *map(str, cavs), "--out", str(tmp / "keys")], check=True,
                       stdout=subprocess.DEVNULL)
        endpoint = f"tcp/127.0.0.1:{args.port}"
        common = ["--data", args.data, "--split", args.split, "--scenario", scenario, "--fusion", args.fusion,
                  "--backend", backend, "--precision", args.precision if backend != "torch" else "fp32", *frames]
        receiver = subprocess.Popen(COFF + ["node", "receiver", *common, "--cav", str(cavs[0]), "--trust",
                                            str(tmp / "keys" / "trust"), "--out", str(tmp / "rx"), "--listen", endpoint,
                                            "--wait-senders", str(n_senders), "--budget-ms", str(args.budget_ms),
                                            "--link-mbps", str(args.link_mbps), "--rate", str(args.rate)],
                                    env=env, stdout=subprocess.DEVNULL, stderr=open(tmp / "rx.log", "w"))
        senders = [subprocess.Popen(COFF + ["node", "sender", *common, "--cav", str(c), "--key",
                                            str(tmp / "keys" / f"{c}.key"), "--connect", endpoint, *args.sender_flags],
                                    env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for c in cavs[1:]]
        for p in senders + [receiver]:
            p.wait(timeout=600)
        if receiver.returncode:
            print((tmp / "rx.log").read_text()[-3000:])
            raise SystemExit(1)
        rows = [json.loads(line) for line in (tmp / "rx" / "stats.jsonl").read_text().splitlines()]
    return rows[1:], cavs[1:]  # the first frame waits for the senders' start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--senders", type=int, nargs="+", default=[1, 3], help="one fleet per count, in turn")
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--fusion", default="coff")
    parser.add_argument("--budget-ms", type=float, default=60.0)
    parser.add_argument("--link-mbps", type=float, default=27.0)
    parser.add_argument("--rate", type=float, default=10.0, help="the receiver's replay rate, Hz (0: back to back)")
    parser.add_argument("--port", type=int, default=17533)
    parser.add_argument("--backend", choices=BACKENDS + ("compare",), default="auto",
                        help="every node's --backend; compare: each fleet with the fastest installed runtime, then "
                             "with eager torch")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32", help="every runtime node's --precision")
    parser.add_argument("sender_flags", nargs="*", help="after --: extra flags for every sender")
    args = parser.parse_args()
    dataset = OPV2VDataset(args.data, args.split)
    scenario = dataset.scenarios()[0]
    backends = fleet_backends(args.backend)
    suffix = "" if args.precision == "fp32" else f" {args.precision}"
    label = {b: b if b == "torch" else f"{resolve_backend(b)}{suffix}" + (" (auto)" if b == "auto" else "") for b in backends}
    grids = {b: prewarm(args, dataset, scenario, dataset.cav_ids(scenario)[0], b) for b in backends}
    print(f"{scenario}: 1 receiver + {' or '.join(map(str, args.senders))} senders, each its own process, on "
          f"{os.cpu_count()} cores; --fusion {args.fusion} on {'; '.join(sorted(set(grids.values())))}, backend "
          f"{args.backend} ({', '.join(label.values())}), sender flags {args.sender_flags or 'default'}, link "
          f"{args.link_mbps:g} Mbit/s, deadline capture + {args.budget_ms:g} ms, receiver at {args.rate:g} Hz; "
          f"frames after the first (times over the processed ones)\n")
    print("| senders | backend | frames | skipped | capture to boxes ms (median / p90 / max) | own work ms | wait ms | "
          "mean bytes/message | senders used (mean) | late | lost | reused | missing (running senders) | "
          "frames that waited past the deadline | rejected |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    targets = []
    for n_senders in args.senders:
        for backend in backends:
            load = os.getloadavg()[0]
            captured, running = run_fleet(args, dataset, scenario, n_senders, backend)
            rows = [r for r in captured if not r.get("skipped")]
            missing = sum(1 for r in rows for m in r["missing"] if str(m) in set(map(str, running)))
            rejected = {}
            for r in rows:
                for reason, n in r["rejections"].items():
                    rejected[reason] = rejected.get(reason, 0) + n
            late = sum(len(r["late"]) for r in rows)
            lost = sum(len(r["lost"]) for r in rows)
            waited_late = sum(1 for r in rows if r["late"] and r["latency_ms"]["wait"] > args.budget_ms)
            sizes = [np.mean(list(r["bytes"].values())) for r in rows if r["bytes"]]
            sent = f"{np.mean(sizes):,.0f}" if sizes else "none"
            reused = sum(len(r.get("reused", {})) for r in rows)
            print(f"| {n_senders} | {label[backend]} | {len(captured)} | {len(captured) - len(rows)} | "
                  f"{_stats(rows, 'end_to_end')} | {_stats(rows, 'own_work')} | {_stats(rows, 'wait')} | {sent} | "
                  f"{np.mean([len(r['senders_used']) for r in rows]):.2f} | {late} | {lost} | {reused} | {missing} | "
                  f"{waited_late} | {rejected or 'none'} (load before {load:.2f}) |", flush=True)
            targets.append(_target_row(n_senders, label[backend], captured, rejected.get("stale", 0)))
    print(f"\nTargets (issue #27; 10 Hz wall clock, one sender: >= {100 * TARGET_FUSED:g} % of frames fused with the "
          f"sender's map for that frame, {TARGET_STALE} refused as stale; three senders reported). Shares of all "
          f"captured frames after the first; 'every sender': with the map of each running sender\n")
    print("| senders | backend | frames | every sender, same frame | every sender, reused for one or more | "
          "every sender, any map | ego-only | skipped | refused as stale |")
    print("|---|---|---|---|---|---|---|---|---|")
    print("\n".join(targets))
    return 0


def fused_shares(captured: list[dict], n_senders: int) -> dict[str, float]:
    """Shares of the captured frames: fused with every sender's map for that frame (same), with every sender
    but an earlier map of one or more (reused), ego-only, skipped; a frame with only some senders is in none."""
    def share(test) -> float:
        return float(np.mean([test(r) for r in captured])) if captured else 0.0

    def used(r: dict) -> int:
        return len(r.get("senders_used", []))

    def fresh(r: dict) -> int:
        return used(r) - len(r.get("reused", {}))

    return {"same": share(lambda r: not r.get("skipped") and fresh(r) >= n_senders),
            "reused": share(lambda r: not r.get("skipped") and used(r) >= n_senders > fresh(r)),
            "ego": share(lambda r: not r.get("skipped") and used(r) == 0),
            "skipped": share(lambda r: bool(r.get("skipped")))}


def _target_row(n_senders: int, backend: str, captured: list[dict], stale: int) -> str:
    """One line of the targets table: the target is on the same-frame share (one sender); any map is reported."""
    shares = fused_shares(captured, n_senders)
    if n_senders == 1:
        marks = tuple("ok" if ok else "**MISSED**" for ok in (shares["same"] >= TARGET_FUSED, stale <= TARGET_STALE))
    else:
        marks = ("(reported)", "(reported)")
    pct = {k: f"{100 * v:.1f} %" for k, v in shares.items()}
    return (f"| {n_senders} | {backend} | {len(captured)} | {pct['same']} {marks[0]} | {pct['reused']} | "
            f"{100 * (shares['same'] + shares['reused']):.1f} % (reported) | {pct['ego']} | {pct['skipped']} | "
            f"{stale} {marks[1]} |")


if __name__ == "__main__":
    sys.exit(main())
