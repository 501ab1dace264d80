#!/usr/bin/env bash
# One network for every method (issue #19; docs/training.md): each method fine-tuned from the same
# shared start with coff/configs/unified.yaml, the same data, steps, seed and schedule, in two chains
# (one torch thread each, one per core).  Resumable: rerun with the same arguments to continue.
# usage: scripts/train_unified.sh DATA RUNS_DIR STEPS INIT [ALIGN]
#   INIT: the shared start (a run folder or .safetensors); ALIGN: features (default, the
#   broadcastable runs <method>) or points (the upper-bound runs <method>_points).
#   FRAME_CACHE=DIR keeps the frames read as pickles there, shared by both chains (coff train --frame-cache).
set -euo pipefail
DATA=${1:?DATA}; RUNS=${2:?RUNS_DIR}; STEPS=${3:?STEPS}; INIT=${4:?INIT}; ALIGN=${5:-features}
COFF=${COFF:-coff}
CONFIG=coff/configs/unified.yaml
mkdir -p "$RUNS"
run() {  # FUSION: one run, resumed when it has a checkpoint
  local name=$1
  [ "$ALIGN" = points ] && name=${1}_points
  local again=() cache=()
  [ -n "${FRAME_CACHE:-}" ] && cache=(--frame-cache "$FRAME_CACHE")
  [ -f "$RUNS/$name/state.pt" ] && again=(--resume)
  $COFF train --data "$DATA" --fusion "$1" --align "$ALIGN" --config "$CONFIG" --init "$INIT" \
    --out "$RUNS/$name" --steps "$STEPS" --threads 1 "${cache[@]}" "${again[@]}"
}
# CHAIN_A / CHAIN_B: the methods of each chain (one per core), in order
if [ "$ALIGN" = points ]; then
  CHAIN_A=${CHAIN_A:-fcooper coff_noenh}; CHAIN_B=${CHAIN_B:-coff attfuse}
else
  CHAIN_A=${CHAIN_A:-fcooper coff_noenh ego}; CHAIN_B=${CHAIN_B:-attfuse coff early}
fi
chain_a() { for m in $CHAIN_A; do run "$m"; done; }
chain_b() { for m in $CHAIN_B; do run "$m"; done; }
chain_a > "$RUNS/chain_a_$ALIGN.log" 2>&1 &
chain_b > "$RUNS/chain_b_$ALIGN.log" 2>&1 &
wait
