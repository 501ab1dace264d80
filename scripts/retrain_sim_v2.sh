#!/usr/bin/env bash
# Retrain the shipped weights on simulator v2 (issue #12; docs/training.md): each run fine-tunes the
# weights it replaces, with the real-data augmentations of coff/configs/finetune.yaml and
# extractor_finetune.yaml.  Two chains, one per core; resumable (rerun to continue).
# usage: scripts/retrain_sim_v2.sh DATA RUNS_DIR WEIGHTS_V1_DIR
set -euo pipefail
DATA=${1:?DATA}; RUNS=${2:?RUNS_DIR}; V1=${3:?folder with the simulator-v1 weights (git show)}
COFF=${COFF:-coff}
export COFF
EXT=coff/configs/extractor_finetune.yaml
chain_a() {
  INIT=$V1/ego.safetensors scripts/train_methods.sh "$DATA" "$RUNS" 1500 ego:ego:features
  INIT=$V1/early.safetensors scripts/train_methods.sh "$DATA" "$RUNS" 500 early:early:features
  INIT=$V1/fcooper_backbone.safetensors scripts/train_methods.sh "$DATA" "$RUNS" 400 fcooper_pts:fcooper:points
}
chain_b() {
  INIT=$V1/fcooper.safetensors scripts/train_methods.sh "$DATA" "$RUNS" 1000 fcooper_ext:fcooper:points:$EXT
  INIT=$RUNS/fcooper_ext scripts/train_methods.sh "$DATA" "$RUNS" 300 coff_noenh_ext:coff_noenh:points:$EXT \
    coff_ext:coff:points:$EXT
  INIT=$V1/coff_noenh_backbone.safetensors scripts/train_methods.sh "$DATA" "$RUNS" 300 coff_noenh:coff_noenh:points
  INIT=$V1/coff_backbone.safetensors scripts/train_methods.sh "$DATA" "$RUNS" 300 coff:coff:points
}
chain_a > "$RUNS/chain_a.log" 2>&1 &
chain_b > "$RUNS/chain_b.log" 2>&1 &
wait
