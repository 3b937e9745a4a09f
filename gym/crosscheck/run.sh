#!/usr/bin/env bash
# The whole cross-check, end to end (README.md beside this file):
#
#   1. release builds: `server` and the tether_sim wheel (skipped with SKIP_BUILD=1);
#   2. a venv of its own (target/crosscheck-venv) with torch, Stable-Baselines3
#      and the tether_sim wheel;
#   3. SB3's TD3, seeds 1-3, 2e4 steps each  -> runs/crosscheck/sb3/td3/seedN
#   4. the Python TD3+OE, seeds 1-3          -> runs/crosscheck/python/td3oe/seedN
#      (PYTHON_TD3=1: also its --method td3  -> runs/crosscheck/python/td3/seedN)
#   5. Tether's td3 and td3oe, seeds 1-3     -> runs/crosscheck/tether/METHOD/seedN
#   6. check_networks.py: the PyTorch actor against Tether's model.onnx
#   7. compare.py                            -> runs/crosscheck/compare.md (and stdout)
#
# Wall times are appended to runs/crosscheck/times.log. A run whose
# summary.json exists is kept, so an interrupted experiment resumes where it
# stopped (the interrupted run itself starts again).
#
#   bash gym/crosscheck/run.sh
#
# Settings (environment variables): STEPS (20000), SEEDS ("1 2 3"), EXPERT
# (dwa), ROOT (runs/crosscheck), VENV (target/crosscheck-venv), THREADS
# (torch threads per Python run, 1), SKIP_BUILD, PYTHON_TD3, SERVER (passed
# to tether_runs.sh).
set -euo pipefail
cd "$(dirname "$0")/../.."

STEPS=${STEPS:-20000}
SEEDS=${SEEDS:-"1 2 3"}
EXPERT=${EXPERT:-dwa}
ROOT=${ROOT:-runs/crosscheck}
VENV=${VENV:-target/crosscheck-venv}
THREADS=${THREADS:-1}
TARGET=${CARGO_TARGET_DIR:-target}
TIMES="$ROOT/times.log"
# Versions on PyPI when the experiment was written; torch's Linux wheel
# brings its CUDA libraries (several GB), unused on this CPU-only machine.
TORCH=torch==2.15.0
SB3=stable-baselines3==2.9.2
GYMNASIUM=gymnasium==1.4.0
NUMPY=numpy==2.4.6
ONNXRUNTIME=onnxruntime==1.31.1  # check_networks.py reads Tether's model.onnx

mkdir -p "$ROOT"

source gym/crosscheck/timed.sh

build() {
  cargo build --release -p server
  # maturin comes with the project's .venv (scripts/venv.sh makes it).
  source scripts/venv.sh
  .venv/bin/maturin build --quiet --release -i .venv/bin/python -m gym/Cargo.toml --out "$TARGET/wheels/release"
}

install() {
  [ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check "$TORCH" "$SB3" "$GYMNASIUM" "$NUMPY" \
    "$ONNXRUNTIME"
  # The release wheel when there is one (the simulator runs several times
  # faster than in the dev wheel scripts/test.sh builds).
  local wheel
  wheel=$(ls "$TARGET"/wheels/release/tether_sim-*.whl 2>/dev/null | head -n 1 || true)
  [ -n "$wheel" ] || wheel=$(ls "$TARGET"/wheels/dev/tether_sim-*.whl | head -n 1)
  echo "tether_sim wheel: $wheel"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check --no-deps --force-reinstall "$wheel"
}

# python_runs LEARNER METHOD SCRIPT [ARGS...]: every seed of one Python learner.
python_runs() {
  local learner=$1 method=$2 script=$3
  shift 3
  for seed in $SEEDS; do
    local out="$ROOT/$learner/$method/seed$seed"
    if [ -f "$out/summary.json" ]; then
      echo "$learner $method seed $seed: done ($out/summary.json)"
      continue
    fi
    rm -rf "$out"
    echo "$learner $method seed $seed -> $out"
    timed "$learner $method seed $seed ($STEPS steps)" \
      "$VENV/bin/python" "gym/crosscheck/$script" --seed "$seed" --steps "$STEPS" --expert "$EXPERT" \
      --threads "$THREADS" --out "$out" "$@"
  done
}

compare() {
  "$VENV/bin/python" gym/crosscheck/compare.py --root "$ROOT" --steps "$STEPS" > "$ROOT/compare.md"
}

echo "== cross-check: $STEPS steps, seeds $SEEDS, expert $EXPERT, into $ROOT"
start_all=$(date +%s.%N)
if [ -z "${SKIP_BUILD:-}" ]; then
  timed "build (server, tether_sim wheel; release)" build
fi
timed "venv and installs ($VENV)" install
python_runs sb3 td3 sb3_td3.py
python_runs python td3oe td3oe.py --method td3oe
if [ -n "${PYTHON_TD3:-}" ]; then
  python_runs python td3 td3oe.py --method td3
fi
SERVER=${SERVER:-$TARGET/release/server} STEPS=$STEPS SEEDS=$SEEDS EXPERT=$EXPERT ROOT=$ROOT \
  bash gym/crosscheck/tether_runs.sh
# The PyTorch networks against Tether's exported actors (seconds).
for method in td3 td3oe; do
  run="$ROOT/tether/$method/seed${SEEDS%% *}"
  # A mismatch is reported, not fatal: the curves are still worth reading.
  "$VENV/bin/python" gym/crosscheck/check_networks.py --run "$run" | tee -a "$ROOT/check_networks.jsonl" \
    || echo "check_networks.py: the PyTorch actor differs from $run/model.onnx" >&2
done
timed "compare" compare
cat "$ROOT/compare.md"
printf '%s\tthe whole experiment\t%s s\n' "$(date -Iseconds)" \
  "$(awk -v a="$start_all" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')" >> "$TIMES"
echo "== wall times: $TIMES"
