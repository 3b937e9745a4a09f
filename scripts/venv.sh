#!/usr/bin/env bash
# Sourced by scripts/test.sh and scripts/quickstart.sh: a project-local Python
# venv (.venv) with the onnxruntime wheel, whose libonnxruntime.so `ort` loads
# (load-dynamic; nothing is downloaded at build or run time), onnx for
# onnx.checker, eclipse-zenoh for the Python client example, and rosbags (an
# independent ROS 2 CDR encoder and type hasher for the ROS 2 wire tests);
# exports ORT_DYLIB_PATH and TETHER_PYTHON.
if ! .venv/bin/python -c "import onnxruntime, onnx, zenoh, rosbags" 2>/dev/null; then
  python3 -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check \
    onnxruntime==1.31.1 onnx==1.23.2 eclipse-zenoh==1.10.2 rosbags==0.11.9
fi
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  lib=$(ls .venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)
  export ORT_DYLIB_PATH="$PWD/$lib"
fi
export TETHER_PYTHON="${TETHER_PYTHON:-$PWD/.venv/bin/python}"
