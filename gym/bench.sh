#!/usr/bin/env bash
# Python's steps/s (gym/bench.py) beside sim_worker bench's, release builds
# of both, in one run on this machine. The release wheel goes into a venv of
# its own (target/bench-venv), so .venv keeps the tests' dev wheel.
#
#   bash gym/bench.sh [STEPS]      # default 2000
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
steps=${1:-2000}
target=${CARGO_TARGET_DIR:-target}
cargo build --release -p sim_worker
.venv/bin/maturin build --quiet --release -i .venv/bin/python -m gym/Cargo.toml --out "$target/wheels/release"
[ -x target/bench-venv/bin/python ] || python3 -m venv --system-site-packages target/bench-venv
target/bench-venv/bin/pip install --quiet --disable-pip-version-check gymnasium==1.4.0 numpy==2.4.6
target/bench-venv/bin/pip install --quiet --disable-pip-version-check --no-deps --force-reinstall \
    "$target"/wheels/release/tether_sim-*.whl
echo "# sim_worker bench --steps $steps"
"$target/release/sim_worker" bench --steps "$steps" --teb-calls 1
echo "# gym/bench.py --steps $steps --n 2"
target/bench-venv/bin/python gym/bench.py --steps "$steps" --n 2
