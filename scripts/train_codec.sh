#!/usr/bin/env bash
# The codec stage (docs/training.md), side by side (one torch thread each), from the shipped <method>
# weights, for METHODS (default "fcooper coff"; also attfuse, coff_noenh):
#  - a feature method becomes <method>_c32, fine-tuned with coff/configs/codec.yaml (issue #20), or with
#    CODEC=rot <method>_c32rot, fine-tuned with coff/configs/codec_rot.yaml (senders' frames turned);
#  - ego and early send no map, so they get the same stage without the codec
#    (coff/configs/codec_stage.yaml) and become <method>_3500: equal budgets (issue #19).
# PRECISION=bf16 trains under bfloat16 autocast (train.precision; docs/training.md).
# Resumable: rerun with the same arguments to continue.
# usage: [METHODS="..."] [CODEC=rot] [PRECISION=bf16] scripts/train_codec.sh DATA RUNS_DIR STEPS
set -euo pipefail
DATA=${1:?DATA}; RUNS=${2:?RUNS_DIR}; STEPS=${3:?STEPS}
COFF=${COFF:-coff}
mkdir -p "$RUNS"
run() {  # FUSION NAME CONFIG
  local again=()
  [ -f "$RUNS/$2/state.pt" ] && again=(--resume)
  $COFF train --data "$DATA" --fusion "$1" --config "$3" --init "$1" --out "$RUNS/$2" \
    --steps "$STEPS" --threads 1 ${PRECISION:+--precision "$PRECISION"} "${again[@]}"
}
for method in ${METHODS:-fcooper coff}; do
  case $method in
    ego|early) name=${method}_3500; config=coff/configs/codec_stage.yaml ;;
    *) name=${method}_c32${CODEC:-}; config=coff/configs/codec${CODEC:+_$CODEC}.yaml ;;
  esac
  run "$method" "$name" "$config" > "$RUNS/$name.log" 2>&1 &
done
wait
