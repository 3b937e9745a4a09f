#!/usr/bin/env bash
# Every shipped actor (docs/table1/models) and both planners on Table I's 100
# paired episodes, with the safety layer on (the default) and off
# (--no-shield), then the multi-seed tables of each (docs/RESULTS.md, "The
# safety layer"). About 15 min per expert and setting on two cores.
#
#   bash scripts/shield_evals.sh [OUT]    # default OUT: runs/shield
#
# OUT/NAME holds each evaluation (eval.json, episodes.jsonl, contacts.jsonl,
# signals.jsonl), OUT/NAME.summary.json its Table I, OUT/seeds_NAME.json the
# multi-seed table, OUT/times.log the wall time of each.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/shield}
mkdir -p "$OUT"
source scripts/venv.sh
bin=${TETHER_BIN:-target/release}
[ -n "${TETHER_BIN:-}" ] || cargo build --release -p sim_worker
models=docs/table1/models

# --policy NAME=MODEL for every shipped actor trained against the expert.
policies() {
    for m in "$models"/*_"$1"_seed*.onnx; do
        printf -- '--policy %s=%s ' "$(basename "$m" .onnx)" "$m"
    done
}

for expert in dwa teb; do
    for setting in on off; do
        name=shield_${expert}_${setting}
        flags=()
        [ "$setting" = off ] && flags=(--no-shield)
        t0=$(date +%s)
        # shellcheck disable=SC2046
        "$bin/sim_worker" eval --planner "$expert" --episodes 100 --seed 1 --threads 2 \
            $(policies "$expert") "${flags[@]}" --out "$OUT/$name" \
            --summary-json "$OUT/$name.summary.json" > "$OUT/$name.txt"
        echo "$(date -u +%FT%TZ) $name wall=$(( $(date +%s) - t0 ))s" >> "$OUT/times.log"
        "$bin/sim_worker" seeds --eval "$OUT/$name" --baseline "$expert" --paper "$expert" \
            --json "$OUT/seeds_$name.json" > "$OUT/seeds_$name.txt"
    done
    # Each method with the layer off against on, episode by episode.
    "$bin/sim_worker" paired --a "$OUT/shield_${expert}_off" --b "$OUT/shield_${expert}_on" \
        --json "$OUT/paired_$expert.json" > "$OUT/paired_$expert.txt"
done
