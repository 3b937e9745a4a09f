#!/usr/bin/env bash
# RL+OE with g_max 2 (lambda0 0.5, the same certified radius as the paper
# preset's g_max 10 and lambda0 0.1) beside the authors' setting, per expert,
# on Table I's 100 paired episodes, with the safety layer off (as Table I) and
# on, then the multi-seed rows, each g_max 2 actor off against on, and Figures 4-8
# (docs/RESULTS.md, "RL+OE with g_max 2"). The actors come from
# `bash scripts/table1.sh train` (td3oe_EXPERT_gmax2_seedK) and are committed
# as docs/table1/models/td3oe_EXPERT_gmax2_seedK.onnx. On two cores: DWA about
# 1 min, TEB about 11 min (docs/BENCHMARKS.md).
#
#   bash scripts/gmax2_evals.sh [OUT]    # default OUT: runs/gmax2
#
# GMAX2_EXPERTS (default "dwa teb") names the experts; an expert without all
# three g_max 2 actors is skipped. OUT/gmax2_EXPERT_{off,on} hold the
# evaluations (their .summary.json the Table I of each), OUT/seeds_*.json the
# multi-seed rows, OUT/paired_EXPERT.json each method off against on,
# OUT/binds_EXPERT.json how often the trust region's projection would bind,
# OUT/figures/gmax2_EXPERT Figures 4-8 from the evaluation without the layer,
# OUT/times.log the wall time of each.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/gmax2}
mkdir -p "$OUT"
source scripts/venv.sh
source scripts/eval_lib.sh
release_bin -p sim_worker -p server
M=docs/table1/models

# --policy NAME=MODEL for each committed actor named.
policies() { for n in "$@"; do printf -- '--policy %s=%s ' "$n" "$M/$n.onnx"; done; }

for expert in ${GMAX2_EXPERTS:-dwa teb}; do
    authors=() gmax2=()
    for seed in 1 2 3; do
        authors+=("td3oe_${expert}_seed$seed")
        gmax2+=("td3oe_${expert}_gmax2_seed$seed")
    done
    missing=0
    for n in "${authors[@]}" "${gmax2[@]}"; do [ -f "$M/$n.onnx" ] || missing=1; done
    if [ "$missing" = 1 ]; then
        echo "skipping $expert: not every actor of ${authors[*]} ${gmax2[*]} is in $M" >&2
        continue
    fi
    # Without the layer, as Table I: both settings in one evaluation, for
    # the figures. With it: the g_max 2 actors, pooled with the authors'
    # setting's committed evaluation with the layer (the same episodes;
    # `seeds` refuses evaluations whose baselines differ).
    # shellcheck disable=SC2046
    timed_eval "$OUT" "gmax2_${expert}_off" --planner "$expert" --no-shield \
        $(policies "${authors[@]}" "${gmax2[@]}")
    # shellcheck disable=SC2046
    timed_eval "$OUT" "gmax2_${expert}_on" --planner "$expert" $(policies "${gmax2[@]}")
    "$bin/sim_worker" seeds --eval "$OUT/gmax2_${expert}_off" --baseline "$expert" \
        --paper "$expert" --json "$OUT/seeds_gmax2_${expert}_off.json" \
        > "$OUT/seeds_gmax2_${expert}_off.txt"
    "$bin/sim_worker" seeds --eval "$OUT/gmax2_${expert}_on" \
        --eval "docs/table1/evals/shield_${expert}_on" --baseline "$expert" --paper "$expert" \
        --json "$OUT/seeds_gmax2_${expert}_on.json" > "$OUT/seeds_gmax2_${expert}_on.txt"
    # How often the server's projection onto the eps_max ball would bind.
    python3 scripts/projection_binds.py "$OUT/gmax2_${expert}_off" \
        --json "$OUT/binds_$expert.json" > "$OUT/binds_$expert.txt"
    # The g_max 2 actors with the layer off against on, episode by episode.
    "$bin/sim_worker" paired --a "$OUT/gmax2_${expert}_off" --b "$OUT/gmax2_${expert}_on" \
        --json "$OUT/paired_$expert.json" > "$OUT/paired_$expert.txt"
    rows=gmax2_${expert}_off/$expert
    for n in "${authors[@]}" "${gmax2[@]}"; do rows+=",gmax2_${expert}_off/$n"; done
    "$bin/server" figures --runs "$OUT" --rows "$rows" --baseline "gmax2_${expert}_off/$expert" \
        --out "$OUT/figures/gmax2_$expert"
done
