#!/usr/bin/env bash
# Every shipped actor (docs/table1/models) and both planners on Table I's 100
# paired episodes, with the safety layer on (the default) and off
# (--no-shield), then the multi-seed tables of each (docs/RESULTS.md, "The
# safety layer"). On two cores: DWA 1.5 min a setting, TEB 9-12 min.
#
#   bash scripts/shield_evals.sh [OUT]    # default OUT: runs/shield
#
# SHIELD_EXPERTS (default "dwa teb") names the planners to evaluate against;
# the trained actor's evaluation is DWA's.
#
# OUT/NAME holds each evaluation (eval.json, episodes.jsonl, contacts.jsonl,
# signals.jsonl), OUT/NAME.summary.json its Table I, OUT/seeds_NAME.json the
# multi-seed table, OUT/paired_EXPERT.json each method off against on,
# OUT/times.log the wall time of each. docs/table1/evals/shield_*_on and
# docs/table1/shield/ hold what it wrote (without signals.jsonl).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/shield}
mkdir -p "$OUT"
source scripts/venv.sh
source scripts/eval_lib.sh
release_bin -p sim_worker
models=docs/table1/models

# --policy NAME=MODEL for every shipped actor trained against the expert.
policies() {
    for m in "$models"/*_"$1"_seed*.onnx; do
        printf -- '--policy %s=%s ' "$(basename "$m" .onnx)" "$m"
    done
}

experts=${SHIELD_EXPERTS:-dwa teb}
for expert in $experts; do
    for setting in on off; do
        name=shield_${expert}_${setting}
        flags=()
        [ "$setting" = off ] && flags=(--no-shield)
        # shellcheck disable=SC2046
        timed_eval "$OUT" "$name" --planner "$expert" $(policies "$expert") "${flags[@]}"
        "$bin/sim_worker" seeds --eval "$OUT/$name" --baseline "$expert" --paper "$expert" \
            --json "$OUT/seeds_$name.json" > "$OUT/seeds_$name.txt"
    done
    # Each method with the layer off against on, episode by episode.
    "$bin/sim_worker" paired --a "$OUT/shield_${expert}_off" --b "$OUT/shield_${expert}_on" \
        --json "$OUT/paired_$expert.json" > "$OUT/paired_$expert.txt"
done

# RL+OE(DWA) trained with the layer in the loop, beside the same seed trained
# without it, both on and off. The actor comes from (27 min on two cores):
#   server train --method td3oe --expert dwa --steps 100000 --seed 1 \
#       --out runs/shield/td3oe_dwa_shielded_seed1 --config CONFIG
# with CONFIG holding the layer's defaults as a [shield] table (margin = 0.02,
# margin_speed = 1.0, floor = 0.005, dt = 0.05); its model.onnx is committed
# as docs/table1/models/td3oe_dwa_shielded_seed1.onnx.
trained="$models/td3oe_dwa_shielded_seed1.onnx"
if [ -f "$trained" ] && [[ " $experts " == *" dwa "* ]]; then
    for setting in on off; do
        name=shield_trained_dwa_${setting}
        flags=()
        [ "$setting" = off ] && flags=(--no-shield)
        timed_eval "$OUT" "$name" --planner dwa --policy "td3oe_dwa_shielded_seed1=$trained" \
            --policy "td3oe_dwa_seed1=$models/td3oe_dwa_seed1.onnx" "${flags[@]}"
    done
    "$bin/sim_worker" paired --a "$OUT/shield_trained_dwa_off" --b "$OUT/shield_trained_dwa_on" \
        --json "$OUT/paired_trained_dwa.json" > "$OUT/paired_trained_dwa.txt"
fi
