#!/usr/bin/env bash
# A further equal stage for the broadcast weights (docs/training.md, "A longer stage"): each of METHODS
# (default "fcooper ego") starts from the weights a vehicle runs (fcooper_c32 / ego_3500 / early_3500 /
# coff_c32 ...) and trains STEPS more steps with the stage's config, in bfloat16 (train.precision),
# side by side, one thread each, into RUNS_DIR/<weights>_plus<STEPS>.
# Resumable: rerun with the same arguments to continue.
# usage: [METHODS="..."] [PRECISION=fp32] scripts/train_longer.sh DATA RUNS_DIR STEPS
set -euo pipefail
DATA=${1:?DATA}; RUNS=${2:?RUNS_DIR}; STEPS=${3:?STEPS}
COFF=${COFF:-coff}
mkdir -p "$RUNS"
for method in ${METHODS:-fcooper ego}; do
  case $method in
    ego|early) start=${method}_3500; config=coff/configs/codec_stage.yaml ;;
    *) start=${method}_c32; config=coff/configs/codec.yaml ;;
  esac
  out="$RUNS/${start}_plus$STEPS"
  again=()
  [ -f "$out/state.pt" ] && again=(--resume)
  $COFF train --data "$DATA" --fusion "$method" --config "$config" --init "$start" --out "$out" \
    --steps "$STEPS" --threads 1 --precision "${PRECISION:-bf16}" "${again[@]}" > "$out.log" 2>&1 &
done
wait
