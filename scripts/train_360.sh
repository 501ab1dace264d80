#!/usr/bin/env bash
# The 360-degree retrain (docs/training.md): each method from its front-grid broadcast weights (ego_3500,
# early_3500, <method>_c32), the same steps, data, order, schedule and seed, side by side (one torch
# thread each).  The feature methods learn with the wire codec in the loop (coff/configs/retrain_360.yaml),
# ego and early without one (retrain_360_nocodec.yaml).  POINT_AXES (sensor | polar, default: the
# config's) overrides model.point_axes: the A/B of the sender-cell fix; the config each run used is
# written beside it (RUNS/<run>.yaml) and into the run's config.yaml.
# The ablations that no clone carries are retrained with the same script from the shipped weights:
#   INIT=shipped ALIGN=points SUFFIX=_points METHODS="fcooper coff" (the align: points twins),
#   INIT=shipped POINT_AXES=polar SUFFIX=_polar (polar pillar features), from fcooper / coff.
# provmax (coff.fusion.provenance) starts from the shipped fcooper weights (its learned part from zero), so
# its A/B is INIT=shipped METHODS="fcooper provmax" PRECISION=bf16 SUFFIX=_ab (docs/training.md, "provmax").
# PRECISION (fp32 | bf16) overrides train.precision; SENDER_ONLY_WEIGHT sets train.sender_only_weight (the loss
# weight of the cars only a sender sees); VAL_EVERY sets train.val_every (validations of a long stage).
# Resumable: rerun with the same arguments to continue.
# usage: [METHODS="fcooper coff"] [POINT_AXES=polar] [ALIGN=points] [INIT=shipped] [SUFFIX=_polar] [PRECISION=bf16]
#        [SENDER_ONLY_WEIGHT=3] [VAL_EVERY=150] [CONFIG=coff/configs/retrain_360_block1.yaml]
#        scripts/train_360.sh DATA RUNS_DIR STEPS
set -euo pipefail
DATA=${1:?DATA}; RUNS=${2:?RUNS_DIR}; STEPS=${3:?STEPS}
COFF=${COFF:-coff}
mkdir -p "$RUNS"
pids=()
for method in ${METHODS:-fcooper coff}; do
  case $method in
    ego|early) init=${method}_3500; config=coff/configs/retrain_360_nocodec.yaml ;;
    provmax) init=fcooper; config=coff/configs/retrain_360_provmax.yaml ;;
    *) init=${method}_c32; config=coff/configs/retrain_360.yaml ;;
  esac
  [ "${INIT:-}" = shipped ] && [ "$method" != provmax ] && init=$method   # this method's shipped 360-degree weights
  [ -n "${CONFIG:-}" ] && config=$CONFIG   # e.g. coff/configs/retrain_360_block1.yaml (the later cut)
  name=${method}_360${SUFFIX:-}
  used="$RUNS/$name.yaml"
  if [ -n "${POINT_AXES:-}" ]; then
    sed "s/^  point_axes: .*/  point_axes: $POINT_AXES/" "$config" > "$used"
  else
    cp "$config" "$used"
  fi
  if [ -n "${VAL_EVERY:-}" ]; then
    sed -i "s/^  val_every: .*/  val_every: $VAL_EVERY/" "$used"
  fi
  if [ -n "${SENDER_ONLY_WEIGHT:-}" ]; then
    sed -i "s/^  min_points: .*/&\n  sender_only_weight: $SENDER_ONLY_WEIGHT/" "$used"
  fi
  again=()
  [ -f "$RUNS/$name/state.pt" ] && again=(--resume)
  $COFF train --data "$DATA" --fusion "$method" --config "$used" --init "$init" --out "$RUNS/$name" \
    ${ALIGN:+--align "$ALIGN"} ${PRECISION:+--precision "$PRECISION"} \
    --steps "$STEPS" --threads 1 ${FRAME_CACHE:+--frame-cache "$FRAME_CACHE"} "${again[@]}" \
    > "$RUNS/$name.log" 2>&1 &
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=1; done
[ $status = 0 ] || echo "a run failed: see $RUNS/*.log" >&2
exit $status
