"""The V2V runtime end to end on loopback (issue #20): a receiver and N senders as separate processes.

    .venv/bin/python bench/loopback.py --data /tmp/loop_data --senders 3 --link-mbps 27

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

COFF = [sys.executable, "-m", "coff.cli"]


def _stats(rows: list[dict], key: str) -> str:
    values = np.asarray([r["latency_ms"][key] for r in rows], dtype=float)
    return f"{np.median(values):.1f} / {np.percentile(values, 90):.1f} / {values.max():.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--senders", type=int, default=3)
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--fusion", default="coff")
    parser.add_argument("--budget-ms", type=float, default=60.0)
    parser.add_argument("--link-mbps", type=float, default=27.0)
    parser.add_argument("--port", type=int, default=17533)
    parser.add_argument("sender_flags", nargs="*", help="after --: extra flags for every sender")
    args = parser.parse_args()
    dataset = OPV2VDataset(args.data, args.split)
    scenario = dataset.scenarios()[0]
    cavs = dataset.cav_ids(scenario)[:args.senders + 1]
    frames = ["--frames", str(args.frames)] if args.frames else []
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run(COFF + ["keys", "gen", "--ids", *map(str, cavs), "--out", str(tmp / "keys")], check=True,
                       stdout=subprocess.DEVNULL)
        endpoint = f"tcp/127.0.0.1:{args.port}"
        common = ["--data", args.data, "--split", args.split, "--scenario", scenario, "--fusion", args.fusion, *frames]
        receiver = subprocess.Popen(COFF + ["node", "receiver", *common, "--cav", str(cavs[0]), "--trust",
                                            str(tmp / "keys" / "trust"), "--out", str(tmp / "rx"), "--listen", endpoint,
                                            "--wait-senders", str(args.senders), "--budget-ms", str(args.budget_ms),
                                            "--link-mbps", str(args.link_mbps)],
                                    env=env, stdout=subprocess.DEVNULL, stderr=open(tmp / "rx.log", "w"))
        senders = [subprocess.Popen(COFF + ["node", "sender", *common, "--cav", str(c), "--key",
                                            str(tmp / "keys" / f"{c}.key"), "--connect", endpoint, *args.sender_flags],
                                    env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for c in cavs[1:]]
        for p in senders + [receiver]:
            p.wait(timeout=600)
        if receiver.returncode:
            print((tmp / "rx.log").read_text()[-3000:])
            return 1
        rows = [json.loads(line) for line in (tmp / "rx" / "stats.jsonl").read_text().splitlines()]
    rows = rows[1:]  # the first frame waits for the senders' start
    rejected = {}
    for r in rows:
        for reason, n in r["rejections"].items():
            rejected[reason] = rejected.get(reason, 0) + n
    late = sum(len(r["late"]) for r in rows)
    lost = sum(len(r["lost"]) for r in rows)
    waited_late = sum(1 for r in rows if r["late"] and r["latency_ms"]["wait"] > args.budget_ms)
    sent = np.mean([np.mean(list(r["bytes"].values())) for r in rows if r["bytes"]])
    print(f"{scenario}: 1 receiver + {args.senders} senders = {args.senders + 1} processes on {os.cpu_count()} cores, "
          f"{len(rows)} frames after the first, --fusion {args.fusion}, sender flags {args.sender_flags or 'default'}, "
          f"link {args.link_mbps:g} Mbit/s, deadline capture + {args.budget_ms:g} ms; load {os.getloadavg()[0]:.2f}")
    print("\n| capture to boxes ms (median / p90 / max) | own work ms | wait ms | mean bytes/message | "
          "senders used (mean) | late | lost | frames that waited past the deadline |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {_stats(rows, 'end_to_end')} | {_stats(rows, 'own_work')} | {_stats(rows, 'wait')} | {sent:,.0f} | "
          f"{np.mean([len(r['senders_used']) for r in rows]):.2f} | {late} | {lost} | {waited_late} |")
    print(f"\nrejected: {rejected or 'none'}; missing per frame: {[len(r['missing']) for r in rows]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
