#!/usr/bin/env bash
# Train one detector per fusion method (docs/training.md), each with its own fusion in the loop, all
# fine-tuned from the same maxout-trained start with the same data, steps and schedule.
# Resumable: re-running continues each run from its last checkpoint (coff train --resume).
# usage: scripts/train_methods.sh DATA RUNS_DIR STEPS RUN...   where RUN is NAME:FUSION:ALIGN[:CONFIG]
set -euo pipefail
DATA=${1:?DATA}; RUNS=${2:?RUNS_DIR}; STEPS=${3:?STEPS}; shift 3
COFF=${COFF:-coff}
INIT=${INIT:-coff/weights/maxout_features.safetensors}  # the start of every shipped run (README)
for spec in "$@"; do
  IFS=: read -r name fusion align config <<< "$spec"
  config=${config:-coff/configs/finetune.yaml}
  init=(--init "$INIT")
  [ "$config" = coff/configs/extractor.yaml ] && init=()   # another architecture: trained from scratch
  resume=()
  [ -f "$RUNS/$name/state.pt" ] && resume=(--resume)      # continue a run that has a checkpoint
  $COFF train --data "$DATA" --fusion "$fusion" --align "$align" --config "$config" "${init[@]}" \
    --out "$RUNS/$name" --steps "$STEPS" --threads 1 "${resume[@]}"
done
