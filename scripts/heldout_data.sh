#!/usr/bin/env bash
# The held-out evaluation set of issue #19 (docs/results.md): the paper's three scenarios (multi-lane road
# with an HDL-64, intersection and parking lot with a VLP-16) x 1-3 senders, SCENES scenes of FRAMES
# frames each (default 3 x 3: 81 frames), seeds 9101-9109, which no training, validation, demo or
# reproduce run uses.
# usage: scripts/heldout_data.sh OUT_ROOT [SCENES] [FRAMES]
set -euo pipefail
OUT=${1:?usage: scripts/heldout_data.sh OUT_ROOT [SCENES] [FRAMES]}
SCENES=${2:-3}; FRAMES=${3:-3}
COFF=${COFF:-coff}
seed=9100
for spec in multilane:hdl64 intersection:vlp16 parking:vlp16; do
  for senders in 1 2 3; do
    seed=$((seed + 1))
    $COFF simulate --scenario "${spec%%:*}" --lidar "${spec#*:}" --senders $senders --scenarios "$SCENES" \
      --frames "$FRAMES" --split test --seed $seed --out "$OUT"
  done
done
