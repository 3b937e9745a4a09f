#!/usr/bin/env bash
# Table I of the paper preset, every method over several seeds, and the
# ablations (docs/RESULTS.md). Long: about 30 min per 1e5-step run on two
# cores, one run at a time.
#
#   bash scripts/table1.sh train [JOBS]   # every training run not yet done (JOBS: a file of lines as below)
#   bash scripts/table1.sh eval           # the 100 paired episodes of each table
#   bash scripts/table1.sh table          # the multi-seed tables from the evaluations
#
# Runs go to $TABLE1_DIR (default runs/table1): runs/NAME, evals/NAME,
# logs/NAME.log, and times.log (start, end and wall time of every run).
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${TABLE1_DIR:-runs/table1}
mkdir -p "$DIR/runs" "$DIR/evals" "$DIR/logs" "$DIR/configs"

# The ablations' settings, each over the paper preset.
printf '[td3]\nalpha = 0.0\n' > "$DIR/configs/bc.toml"          # imitation only
printf '[td3]\neps_max = 0.5\n' > "$DIR/configs/eps05.toml"     # lambda0 0.05
printf '[td3]\ng_max = 2.0\n' > "$DIR/configs/gmax2.toml"       # lambda0 0.5
printf '[net]\nencoders = "shared"\n' > "$DIR/configs/shared.toml"
printf '[world]\npreset = "tether-v1"\n' > "$DIR/configs/oldworld.toml"
printf '[net]\nsectors = 180\n' > "$DIR/configs/sectors180.toml"

# method expert seed steps name [config]: Table I's seeds, then the ablations
# (5e4 steps, seed 1; against DWA but the last two, which are against TEB),
# then RL+OE with g_max 2 (lambda0 0.5, the same certified radius) per expert.
JOBS_DEFAULT=$(cat <<'EOF'
td3oe dwa 1 100000 td3oe_dwa_seed1
td3oe dwa 1 50000 abl_paper_5e4
td3oe dwa 1 50000 abl_bc_5e4 bc
td3oe dwa 1 50000 abl_eps05_5e4 eps05
td3oe dwa 1 50000 abl_shared_5e4 shared
td3oe dwa 2 100000 td3oe_dwa_seed2
td3oe teb 1 100000 td3oe_teb_seed1
td3oe dwa 3 100000 td3oe_dwa_seed3
td3oe dwa 1 50000 abl_gmax2_5e4 gmax2
td3oe dwa 1 50000 abl_oldworld_5e4 oldworld
td3oe teb 2 100000 td3oe_teb_seed2
td3oe teb 3 100000 td3oe_teb_seed3
td3 dwa 1 100000 td3_dwa_seed1
residual dwa 1 100000 residual_dwa_seed1
applr dwa 1 100000 applr_dwa_seed1
td3 dwa 2 100000 td3_dwa_seed2
residual dwa 2 100000 residual_dwa_seed2
applr dwa 2 100000 applr_dwa_seed2
td3 teb 1 100000 td3_teb_seed1
residual teb 1 100000 residual_teb_seed1
applr teb 1 100000 applr_teb_seed1
td3oe dwa 1 50000 abl_sectors180_5e4 sectors180
td3oe teb 1 50000 abl_teb_paper_5e4
td3oe teb 1 50000 abl_teb_gmax2_5e4 gmax2
td3oe teb 1 100000 td3oe_teb_gmax2_seed1 gmax2
td3oe teb 2 100000 td3oe_teb_gmax2_seed2 gmax2
td3oe teb 3 100000 td3oe_teb_gmax2_seed3 gmax2
td3oe dwa 1 100000 td3oe_dwa_gmax2_seed1 gmax2
td3oe dwa 2 100000 td3oe_dwa_gmax2_seed2 gmax2
td3oe dwa 3 100000 td3oe_dwa_gmax2_seed3 gmax2
EOF
)

# TETHER_BIN: release binaries already built (scripts/eval_lib.sh).
source scripts/eval_lib.sh

train() {
    release_bin -p server -p sim_worker
    local jobs=${1:-}
    while read -r method expert seed steps name config; do
        [ -z "$method" ] && continue
        if [ -f "$DIR/runs/$name/summary.json" ]; then continue; fi
        local extra=()
        [ -n "${config:-}" ] && extra=(--config "$DIR/configs/$config.toml")
        # A run stopped part-way continues from its last checkpoint.
        [ -f "$DIR/runs/$name/checkpoint/meta.json" ] && extra+=(--resume)
        local t0
        t0=$(date +%s)
        echo "$(date -u +%FT%TZ) start $name" >> "$DIR/times.log"
        "$bin/server" train --method "$method" --expert "$expert" --steps "$steps" \
            --seed "$seed" --out "$DIR/runs/$name" "${extra[@]}" > "$DIR/logs/$name.log" 2>&1
        echo "$(date -u +%FT%TZ) end $name wall=$(( $(date +%s) - t0 ))s" >> "$DIR/times.log"
    done < <(if [ -n "$jobs" ]; then cat "$jobs"; else echo "$JOBS_DEFAULT"; fi)
}

# --policy NAME=MODEL for every finished run whose name matches the pattern
# and whose summary says it was trained against the expert.
policies() {
    local pattern=$1 expert=$2
    for d in "$DIR"/runs/$pattern; do
        [ -f "$d/model.onnx" ] && [ -f "$d/summary.json" ] || continue
        grep -q "\"expert\": \"$expert\"" "$d/summary.json" || continue
        printf -- '--policy %s=%s ' "$(basename "$d")" "$d/model.onnx"
    done
}

evaluate() {
    source scripts/venv.sh
    release_bin -p sim_worker
    # The committed tables predate the safety layer: --no-shield, as
    # tests/shipped_actors.rs reproduces them (scripts/shield_evals.sh has the
    # layer on and off).
    local ev="$bin/sim_worker eval --episodes 100 --seed 1 --threads 1 --no-shield"
    # shellcheck disable=SC2046
    $ev --planner dwa $(policies '*_seed*' dwa) --out "$DIR/evals/table1_dwa" \
        --summary-json "$DIR/evals/table1_dwa.json"
    # shellcheck disable=SC2046
    $ev --planner teb $(policies '*_seed*' teb) --out "$DIR/evals/table1_teb" \
        --summary-json "$DIR/evals/table1_teb.json"
    # shellcheck disable=SC2046
    $ev --planner dwa $(policies 'abl_*' dwa) --out "$DIR/evals/ablations_dwa" \
        --summary-json "$DIR/evals/ablations_dwa.json"
    # shellcheck disable=SC2046
    $ev --planner teb $(policies 'abl_*' teb) --out "$DIR/evals/ablations_teb" \
        --summary-json "$DIR/evals/ablations_teb.json"
}

table() {
    release_bin -p sim_worker
    local t=$bin/sim_worker
    $t seeds --eval "$DIR/evals/table1_dwa" --baseline dwa --paper dwa --json "$DIR/evals/seeds_dwa.json"
    $t seeds --eval "$DIR/evals/table1_teb" --baseline teb --paper teb --json "$DIR/evals/seeds_teb.json"
    $t seeds --eval "$DIR/evals/ablations_dwa" --baseline dwa --json "$DIR/evals/seeds_ablations.json"
    $t seeds --eval "$DIR/evals/ablations_teb" --baseline teb --json "$DIR/evals/seeds_ablations_teb.json"
}

case "${1:-}" in
    train) train "${2:-}" ;;
    eval) evaluate ;;
    table) table ;;
    *) echo "usage: $0 train [JOBS] | eval | table" >&2; exit 2 ;;
esac
