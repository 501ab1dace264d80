#!/usr/bin/env bash
# The wire codec runs of issue #20 (docs/training.md): <method>_c32 fine-tuned side by side (one torch
# thread each) with coff/configs/codec.yaml from the shipped <method> weights, for METHODS (default
# "fcooper coff"; also attfuse, coff_noenh).  Resumable: rerun with the same arguments to continue.
# usage: [METHODS="..."] scripts/train_codec.sh DATA RUNS_DIR STEPS
set -euo pipefail
DATA=${1:?DATA}; RUNS=${2:?RUNS_DIR}; STEPS=${3:?STEPS}
COFF=${COFF:-coff}
mkdir -p "$RUNS"
run() {  # FUSION NAME
  local again=()
  [ -f "$RUNS/$2/state.pt" ] && again=(--resume)
  $COFF train --data "$DATA" --fusion "$1" --config coff/configs/codec.yaml --init "$1" --out "$RUNS/$2" \
    --steps "$STEPS" --threads 1 "${again[@]}"
}
for method in ${METHODS:-fcooper coff}; do
  run "$method" "${method}_c32" > "$RUNS/${method}_c32.log" 2>&1 &
done
wait
