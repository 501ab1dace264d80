#!/usr/bin/env bash
# Copy finished runs into coff/weights/ under their method's name (refuses to replace without --overwrite).
# usage: scripts/ship_weights.sh [--overwrite] RUNS_DIR NAME=RUN...     e.g. fcooper=fcooper_pts
set -euo pipefail
overwrite=0
if [ "${1:-}" = "--overwrite" ]; then overwrite=1; shift; fi
RUNS=${1:?RUNS_DIR}; shift
for spec in "$@"; do
  name=${spec%%=*}; run=${spec#*=}
  for pair in "model.safetensors:$name.safetensors" "config.yaml:$name.yaml"; do
    src="$RUNS/$run/${pair%%:*}"; dst="coff/weights/${pair#*:}"
    [ -f "$src" ] || { echo "missing $src" >&2; exit 2; }
    if [ -e "$dst" ] && [ $overwrite = 0 ]; then echo "$dst exists (use --overwrite)" >&2; exit 2; fi
    cp "$src" "$dst"
  done
  echo "shipped $RUNS/$run as coff/weights/$name.*"
done
