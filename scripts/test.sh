#!/usr/bin/env bash
# Run Tether's tests, setting up first what they need beyond Rust:
# scripts/venv.sh (the onnxruntime wheel's library for `ort`, onnx,
# eclipse-zenoh for the Python client test, Gymnasium and pytest for the
# Python environment's tests, which import the extension this build makes),
# then scripts/services.sh installs
# (Debian) and starts PostgreSQL, Chromium, ffmpeg and a font for the portal's
# tests. Nothing is downloaded at build or test time except these PyPI and
# Debian packages, installed once.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
# PostgreSQL, Chromium + chromedriver, ffmpeg, fonts-dejavu-core.
source scripts/services.sh
# proptest's cases from a fixed seed, so a run is repeatable like every
# other seeded test; set PROPTEST_RNG_SEED to explore other cases.
export PROPTEST_RNG_SEED="${PROPTEST_RNG_SEED:-1}"
cargo test --workspace "$@"
