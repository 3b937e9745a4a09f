#!/usr/bin/env bash
# Every committed evaluation against TEB, again: after a change to TEB's
# commands (docs/RESULTS.md says which), the evaluations Table I's TEB rows,
# the baselines against TEB, Figures 4-7 for TEB and the paper world's
# planner table come from. Two threads; about half an hour on two cores.
#
#   bash scripts/teb_evals.sh [OUT]    # default OUT: runs/teb_evals
#
# OUT/NAME holds each evaluation and OUT/NAME.summary.json its Table I;
# OUT/seeds_teb.json the multi-seed rows, OUT/figures/table1_teb Figures 4-7,
# OUT/times.log each one's wall time. docs/table1/evals/{table1,baselines,
# residual,applr}_teb hold what it wrote (without signals.jsonl), and
# docs/table1_paper_dwa_teb.json the planners' table. The safety layer's
# TEB evaluations are `SHIELD_EXPERTS=teb bash scripts/shield_evals.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/teb_evals}
mkdir -p "$OUT"
source scripts/venv.sh
source scripts/eval_lib.sh
release_bin -p sim_worker -p server
M=docs/table1/models

# The committed evaluations predate the safety layer: --no-shield, as
# tests/shipped_actors.rs reproduces them.
run() {
    local name=$1
    shift
    timed_eval "$OUT" "$name" --no-shield "$@"
}

run table1_teb --planner teb \
    --policy td3oe_teb_seed1=$M/td3oe_teb_seed1.onnx \
    --policy td3oe_teb_seed2=$M/td3oe_teb_seed2.onnx \
    --policy td3oe_teb_seed3=$M/td3oe_teb_seed3.onnx
run baselines_teb --planner teb --policy td3_teb_seed1=$M/td3_teb_seed1.onnx
run residual_teb --planner teb --policy residual_teb_seed1=$M/residual_teb_seed1.onnx
run applr_teb --planner teb --policy applr_teb_seed1=$M/applr_teb_seed1.onnx
run paper_dwa_teb --planner dwa,teb

"$bin/sim_worker" seeds --eval "$OUT/table1_teb" --eval "$OUT/baselines_teb" \
    --eval "$OUT/residual_teb" --eval "$OUT/applr_teb" --baseline teb --paper teb \
    --json "$OUT/seeds_teb.json" > "$OUT/seeds_teb.txt"
"$bin/server" figures --runs "$OUT" \
    --rows table1_teb/teb,baselines_teb/td3_teb_seed1,table1_teb/td3oe_teb_seed1,table1_teb/td3oe_teb_seed2,table1_teb/td3oe_teb_seed3,residual_teb/residual_teb_seed1,applr_teb/applr_teb_seed1 \
    --baseline table1_teb/teb --out "$OUT/figures/table1_teb"
