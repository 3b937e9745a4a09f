#!/usr/bin/env bash
# Run Tether's tests, setting up first what they need beyond Rust:
# a project-local Python venv (.venv) with the onnxruntime wheel, whose
# libonnxruntime.so the ONNX parity tests load through `ort` (load-dynamic),
# onnx for onnx.checker, and eclipse-zenoh for the Python client example the
# end-to-end tests run; then scripts/services.sh installs (Debian) and starts
# PostgreSQL, Chromium and ffmpeg for the portal's tests. Nothing is downloaded
# at build or test time except these PyPI and Debian packages, installed once.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! .venv/bin/python -c "import onnxruntime, onnx, zenoh" 2>/dev/null; then
  python3 -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check \
    onnxruntime==1.31.1 onnx==1.23.2 eclipse-zenoh==1.10.2
fi
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  lib=$(ls .venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)
  export ORT_DYLIB_PATH="$PWD/$lib"
fi
export TETHER_PYTHON="${TETHER_PYTHON:-$PWD/.venv/bin/python}"
# PostgreSQL, Chromium + chromedriver, ffmpeg (the portal's tests).
source scripts/services.sh
cargo test --workspace "$@"
