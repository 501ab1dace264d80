#!/usr/bin/env bash
# The simulated training set of the shipped weights (docs/training.md): the three scenarios x
# VLP-16 / HDL-64 x 1-3 senders, 20 scenes of 5 frames each = 1,800 train frames, plus 72 validation
# frames.  Seeds 301-318 (train) and 401-418 (validate) are never used by `coff reproduce` / `coff demo`.
# usage: scripts/training_data.sh OUT_ROOT [SCENES_PER_ROW] [FRAMES]
# LIDARS="hdl64" (default "vlp16 hdl64") makes only those rows, with the seeds they have in the full run,
# so two shells can make the two halves side by side.  VAL_SCENES (default 2) scenes of 2 frames per row
# are simulated for validation: VAL_SCENES=3 gives the 108 held-out frames the AP curves of
# docs/training.md are tracked on.
set -euo pipefail
OUT=${1:?usage: scripts/training_data.sh OUT_ROOT [SCENES_PER_ROW] [FRAMES]}
SCENES=${2:-20}
FRAMES=${3:-5}
COFF=${COFF:-coff}
LIDARS=${LIDARS:-vlp16 hdl64}
VAL_SCENES=${VAL_SCENES:-2}
row() {  # KIND LIDAR SENDERS SCENES FRAMES SPLIT SEED
  local made
  made=$(find "$OUT/$6" -maxdepth 1 -name "$1_$7_*" 2>/dev/null | wc -l || true)  # no split folder yet: 0
  [ "$made" -ge "$4" ] && return 0
  $COFF simulate --scenario "$1" --lidar "$2" --senders "$3" --scenarios "$4" --frames "$5" --split "$6" \
    --seed "$7" --out "$OUT" $([ "$made" -gt 0 ] && echo --overwrite)
}
seed=0
for kind in multilane intersection parking; do
  for lidar in vlp16 hdl64; do
    for senders in 1 2 3; do
      seed=$((seed + 1))
      [[ " $LIDARS " == *" $lidar "* ]] || continue
      # rows an earlier run of this script completed are kept; an unfinished one is made again
      row "$kind" "$lidar" "$senders" "$SCENES" "$FRAMES" train $((300 + seed))
      row "$kind" "$lidar" "$senders" "$VAL_SCENES" 2 validate $((400 + seed))
    done
  done
done
