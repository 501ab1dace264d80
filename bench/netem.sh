#!/usr/bin/env bash
# Run one receiver and one sender in two network namespaces joined by a veth pair shaped with
# tc netem (27 Mbit/s, 20 ms delay, 5 % loss), then summarise stats.jsonl.  Needs root + iproute2.
#   sudo bench/netem.sh DATA_ROOT SCENARIO RECEIVER_ID SENDER_ID [FRAMES]
set -euo pipefail
DATA=${1:?dataset root}; SCENARIO=${2:?scenario}; RX=${3:?receiver cav id}; TX=${4:?sender cav id}; FRAMES=${5:-10}
PY=${PY:-$(pwd)/.venv/bin/python}
WORK=$(mktemp -d)
cleanup() { ip netns del coff_rx 2>/dev/null || true; ip netns del coff_tx 2>/dev/null || true; }
trap cleanup EXIT
cleanup
ip netns add coff_rx && ip netns add coff_tx
ip link add veth_rx type veth peer name veth_tx
ip link set veth_rx netns coff_rx && ip link set veth_tx netns coff_tx
ip -n coff_rx addr add 10.77.0.1/24 dev veth_rx && ip -n coff_tx addr add 10.77.0.2/24 dev veth_tx
for ns in coff_rx coff_tx; do ip -n $ns link set lo up; done
ip -n coff_rx link set veth_rx up && ip -n coff_tx link set veth_tx up
for pair in "coff_rx veth_rx" "coff_tx veth_tx"; do
  set -- $pair
  ip netns exec "$1" tc qdisc add dev "$2" root netem rate 27mbit delay 20ms loss 5%
done
$PY -m coff.cli keys gen --ids "$RX" "$TX" --out "$WORK/keys" >/dev/null
ip netns exec coff_rx $PY -m coff.cli node receiver --data "$DATA" --scenario "$SCENARIO" --cav "$RX" \
  --fusion coff --trust "$WORK/keys/trust" --out "$WORK/out" --frames "$FRAMES" --wait-senders 1 \
  --listen tcp/10.77.0.1:7447 --allow-remote > "$WORK/rx.log" 2>&1 &
RX_PID=$!
ip netns exec coff_tx $PY -m coff.cli node sender --data "$DATA" --scenario "$SCENARIO" --cav "$TX" \
  --key "$WORK/keys/$TX.key" --frames "$FRAMES" --connect tcp/10.77.0.1:7447 --allow-remote > "$WORK/tx.log" 2>&1
wait $RX_PID
$PY - "$WORK/out/stats.jsonl" <<'PY'
import json, sys
import numpy as np
rows = [json.loads(l) for l in open(sys.argv[1])]
used = sum(bool(r["senders_used"]) for r in rows)
tr = [v for r in rows for v in r["latency_ms"]["transport"].values()]
e2e = [r["latency_ms"]["end_to_end"] for r in rows]
rej = {}
for r in rows:
    for k, v in r["rejections"].items():
        rej[k] = rej.get(k, 0) + v
print(f"{len(rows)} frames, fused with the sender in {used}; transport median {np.median(tr) if tr else float('nan'):.1f} ms; "
      f"end-to-end median {np.median(e2e):.0f} ms p95 {np.percentile(e2e, 95):.0f} ms; rejections {rej}")
PY
echo "logs and stats in $WORK"
