"""The V2V runtime end to end on loopback (issues #20, #27): a receiver and N senders as separate processes.

After ``make demo`` (which makes .venv), on an idle machine; the data is docs/benchmarks.md's ``data/loopback``::

    .venv/bin/coff simulate --scenario multilane --lidar vlp16 --senders 3 --scenarios 1 --frames 20 --split test \\
        --seed 5 --out data/loopback
    .venv/bin/python bench/loopback.py --data data/loopback --split test --senders 1 3 --link-mbps 27 \\
        --backend compare

(19 frames after the first, so one frame is 5.3 % of the share: 95 % allows no frame ego-only;
simulate more ``--frames`` for a finer share.  The first frame waits for the senders' start and is left out.)

Targets (issue #27: the fleet at 10 Hz wall clock, a receiver and one sender, each its own process on
the 2 cores): >= 95 % of frames fused with the sender, and none refused as stale; three senders are
reported too.  The last table prints them per fleet and backend.

``--backend`` is passed to every node (``coff node ... --backend``); ``compare`` runs each fleet twice,
with the fastest installed runtime and then with eager torch (one after the other: the processes share
the cores).  Before a fleet with a runtime starts, this process exports the graphs of the nodes' weights
into the runtime cache (``coff.model.runtime.cache_dir``), so the nodes' first frames load them instead of
exporting on the 10 Hz clock.

Every vehicle is its own `coff node` process (N + 1 processes sharing this machine's cores), senders
replay at 10 Hz on the wall clock with their default message, the receiver fuses what arrives by its
deadline (capture + --budget-ms) behind the link model.  From the receiver's stats.jsonl it prints
capture-to-boxes (``end_to_end``: the later of its own encode and the last used message's arrival,
plus its checks, warp, fusion, RPN and NMS), its own work, how long each frame waited, and how many
messages were late or lost.  Extra node flags go after ``--`` (e.g. ``-- --select all --encoding sparse16``,
sent to every sender).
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
        if detector.codec is not None:
            detector.codec.restore(detector.codec.compress(fmap[None]))
    g = detector.cfg.grid
    return f"{'360-degree' if g.x_range[0] < 0 else 'front'} x [{g.x_range[0]:g}, {g.x_range[1]:g}] m"


def run_fleet(args, dataset, scenario: str, n_senders: int, backend: str) -> tuple[list[dict], list[int]]:
    """One receiver and ``n_senders`` senders, each a `coff node` process; the receiver's stats.jsonl rows
    (after the first) and the senders' cav ids."""
    cavs = dataset.cav_ids(scenario)[:n_senders + 1]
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
                                            "--link-mbps", str(args.link_mbps)],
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
    bf16 = " bf16" if args.precision == "bf16" else ""
    label = {b: b if b == "torch" else f"{resolve_backend(b)}{bf16}" + (" (auto)" if b == "auto" else "") for b in backends}
    grids = {b: prewarm(args, dataset, scenario, dataset.cav_ids(scenario)[0], b) for b in backends}
    print(f"{scenario}: 1 receiver + {' or '.join(map(str, args.senders))} senders, each its own process, on "
          f"{os.cpu_count()} cores; --fusion {args.fusion} on {'; '.join(sorted(set(grids.values())))}, backend "
          f"{args.backend} ({', '.join(label.values())}), sender flags {args.sender_flags or 'default'}, link "
          f"{args.link_mbps:g} Mbit/s, deadline capture + {args.budget_ms:g} ms; frames after the first\n")
    print("| senders | backend | frames | capture to boxes ms (median / p90 / max) | own work ms | wait ms | "
          "mean bytes/message | senders used (mean) | late | lost | missing (running senders) | frames that waited past the deadline | "
          "rejected |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    targets = []
    for n_senders in args.senders:
        for backend in backends:
            load = os.getloadavg()[0]
            rows, running = run_fleet(args, dataset, scenario, n_senders, backend)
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
            print(f"| {n_senders} | {label[backend]} | {len(rows)} | {_stats(rows, 'end_to_end')} | {_stats(rows, 'own_work')} | "
                  f"{_stats(rows, 'wait')} | {sent} | {np.mean([len(r['senders_used']) for r in rows]):.2f} | {late} | "
                  f"{lost} | {missing} | {waited_late} | {rejected or 'none'} (load before "
                  f"{load:.2f}) |", flush=True)
            used = [len(r["senders_used"]) for r in rows]
            every = float(np.mean([u >= n_senders for u in used]))
            some = float(np.mean([u >= 1 for u in used]))
            stale = rejected.get("stale", 0)
            if n_senders == 1:
                marks = ("ok" if every >= TARGET_FUSED else "**MISSED**", "ok" if stale <= TARGET_STALE else "**MISSED**")
            else:
                marks = ("(reported)", "(reported)")
            targets.append(f"| {n_senders} | {label[backend]} | {len(rows)} | {100 * every:.1f} % {marks[0]} | "
                           f"{100 * some:.1f} % | {stale} {marks[1]} |")
    print(f"\nTargets (issue #27; 10 Hz wall clock, one sender: >= {100 * TARGET_FUSED:g} % of frames fused with the "
          f"sender, {TARGET_STALE} refused as stale; three senders reported)\n")
    print("| senders | backend | frames | fused with every sender | fused with at least one | refused as stale |")
    print("|---|---|---|---|---|---|")
    print("\n".join(targets))
    return 0


if __name__ == "__main__":
    sys.exit(main())
