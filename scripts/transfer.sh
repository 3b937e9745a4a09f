#!/usr/bin/env bash
# The transfer suite (conditions/transfer.toml): DWA and every shipped DWA
# actor (docs/table1/models/*_dwa_seedK: RL+OE seeds 1-3, RL, Residual and
# APPLR seeds 1-2) on 100 paired episodes under each condition, the safety
# layer on (the default), then the transfer table with RL+OE as the focus
# (docs/RESULTS.md, "Transfer"). The held-out building draws its own
# episodes from the same seeds.
#
#   bash scripts/transfer.sh [OUT]    # default OUT: runs/transfer
#
# TRANSFER_EPISODES (default 100) and TRANSFER_CONDITIONS (default: all,
# comma-separated) narrow it; TRANSFER_POLICIES adds --policy NAME=MODEL
# arguments (a domain-randomised actor, say). OUT/CONDITION holds each
# evaluation, OUT/transfer.{md,json} the table, OUT/times.log the wall time.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/transfer}
mkdir -p "$OUT"
source scripts/venv.sh
source scripts/eval_lib.sh
release_bin -p sim_worker
models=docs/table1/models

policies=()
for m in "$models"/*_dwa_seed*.onnx; do
    policies+=(--policy "$(basename "$m" .onnx)=$m")
done
conditions=()
[ -n "${TRANSFER_CONDITIONS:-}" ] && conditions=(--condition "$TRANSFER_CONDITIONS")
extra=()
# shellcheck disable=SC2206
[ -n "${TRANSFER_POLICIES:-}" ] && extra=($TRANSFER_POLICIES)

t0=$(date +%s)
"$bin/sim_worker" eval --suite conditions/transfer.toml --planner dwa \
    --episodes "${TRANSFER_EPISODES:-100}" --seed 1 --threads 2 \
    "${policies[@]}" "${extra[@]}" "${conditions[@]}" --focus td3oe_dwa \
    --out "$OUT" > "$OUT/suite.txt"
echo "$(date -u +%FT%TZ) transfer episodes=${TRANSFER_EPISODES:-100} wall=$(( $(date +%s) - t0 ))s" >> "$OUT/times.log"
cat "$OUT/transfer.md"
