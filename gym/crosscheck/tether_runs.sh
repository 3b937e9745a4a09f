#!/usr/bin/env bash
# Tether's side of the cross-check: `server train --method td3` and
# `--method td3oe` (the paper preset, DWA expert), seeds 1-3, 2e4 steps each,
# into runs/crosscheck/tether/METHOD/seedN. Each run directory gets Tether's
# own files; compare.py reads its episodes.jsonl (one line per finished
# training episode: episode, seed, env_step, outcome, steps, episode_return,
# collisions; learner/src/run.rs `EpisodeLine`).
#
#   bash gym/crosscheck/tether_runs.sh
#
# Settings (environment variables):
#   SERVER   the server binary (default target/release/server; a dev build
#            works but is several times slower)
#   STEPS    environment steps per run (default 20000)
#   SEEDS    run seeds (default "1 2 3")
#   METHODS  (default "td3 td3oe")
#   EXPERT   (default dwa)
#   ROOT     the experiment's directory (default runs/crosscheck)
#   WARMUP   if set, passed as --warmup (default: the preset's 5000)
#
# A run whose summary.json exists is complete and kept; a run directory
# without one (an interrupted run) is removed and the run started again,
# since a fresh `server train` appends to an existing episodes.jsonl.
# Wall times go to ROOT/times.log, one line per run.
set -euo pipefail
cd "$(dirname "$0")/../.."

SERVER=${SERVER:-${CARGO_TARGET_DIR:-target}/release/server}
STEPS=${STEPS:-20000}
SEEDS=${SEEDS:-"1 2 3"}
METHODS=${METHODS:-"td3 td3oe"}
EXPERT=${EXPERT:-dwa}
ROOT=${ROOT:-runs/crosscheck}
TIMES="$ROOT/times.log"

if [ ! -x "$SERVER" ]; then
  echo "no server binary at $SERVER: cargo build --release -p server (or set SERVER)" >&2
  exit 1
fi
mkdir -p "$ROOT"

source gym/crosscheck/timed.sh

warmup_args=()
if [ -n "${WARMUP:-}" ]; then
  warmup_args=(--warmup "$WARMUP")
fi

for method in $METHODS; do
  for seed in $SEEDS; do
    out="$ROOT/tether/$method/seed$seed"
    if [ -f "$out/summary.json" ]; then
      echo "tether $method seed $seed: done ($out/summary.json)"
      continue
    fi
    rm -rf "$out"
    echo "tether $method seed $seed -> $out"
    timed "tether $method seed $seed ($STEPS steps)" \
      "$SERVER" train --method "$method" --expert "$EXPERT" --steps "$STEPS" --seed "$seed" \
      --out "$out" "${warmup_args[@]}"
  done
done
