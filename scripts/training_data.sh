#!/usr/bin/env bash
# The simulated training set of the shipped weights (docs/training.md): the three scenarios x
# VLP-16 / HDL-64 x 1-3 senders, 20 scenes of 5 frames each = 1,800 train frames, plus 72 validation
# frames.  Seeds 301-318 (train) and 401-418 (validate) are never used by `coff reproduce` / `coff demo`.
# usage: scripts/training_data.sh OUT_ROOT [SCENES_PER_ROW] [FRAMES]
# LIDARS="hdl64" (default "vlp16 hdl64") makes only those rows, with the seeds they have in the full run,
# so two shells can make the two halves side by side.
set -euo pipefail
OUT=${1:?usage: scripts/training_data.sh OUT_ROOT [SCENES_PER_ROW] [FRAMES]}
SCENES=${2:-20}
FRAMES=${3:-5}
COFF=${COFF:-coff}
LIDARS=${LIDARS:-vlp16 hdl64}
seed=0
for kind in multilane intersection parking; do
  for lidar in vlp16 hdl64; do
    for senders in 1 2 3; do
      seed=$((seed + 1))
      [[ " $LIDARS " == *" $lidar "* ]] || continue
      $COFF simulate --scenario $kind --lidar $lidar --senders $senders --scenarios "$SCENES" \
        --frames "$FRAMES" --split train --seed $((300 + seed)) --out "$OUT"
      $COFF simulate --scenario $kind --lidar $lidar --senders $senders --scenarios 2 \
        --frames 2 --split validate --seed $((400 + seed)) --out "$OUT"
    done
  done
done
