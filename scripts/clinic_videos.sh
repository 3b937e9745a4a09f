#!/usr/bin/env bash
# The study's three scenarios in the held-out building (maps/clinic.toml),
# driven by DWA and by seed 1 of every shipped DWA actor (RL+OE, RL,
# Residual, APPLR), rendered top-down to WebM for a study in the portal, as
# the paper filmed its real-world runs:
#
#   bash scripts/clinic_videos.sh [OUT]     # default OUT: runs/clinic_videos
#   server portal --import OUT/*.webm       # then build the study at /admin
#
# OUT/METHOD_SCENARIO.webm per video, OUT/times.log the wall time of each.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/clinic_videos}
mkdir -p "$OUT"
source scripts/venv.sh
source scripts/eval_lib.sh
release_bin -p sim_worker
models=docs/table1/models
for s in hallway_trash_can_person corridor_person doorway_crossing; do
    for method in dwa td3oe td3 residual applr; do
        policy=()
        [ "$method" = dwa ] || policy=(--policy "$models/${method}_dwa_seed1.onnx")
        t0=$(date +%s)
        "$bin/sim_worker" render --map maps/clinic.toml --planner dwa --scenario "$s" \
            "${policy[@]}" --video "$OUT/clinic_${method}_$s.webm"
        echo "$(date -u +%FT%TZ) clinic_${method}_$s wall=$(( $(date +%s) - t0 ))s" >> "$OUT/times.log"
    done
done
ls -l "$OUT"/*.webm
