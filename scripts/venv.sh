#!/usr/bin/env bash
# Sourced by scripts/test.sh and scripts/quickstart.sh: a project-local Python
# venv (.venv) with the onnxruntime wheel, whose libonnxruntime.so `ort` loads
# (load-dynamic; nothing is downloaded at build or run time), onnx for
# onnx.checker, eclipse-zenoh for the Python client example, rosbags (an
# independent ROS 2 CDR encoder and type hasher for the ROS 2 wire tests), and
# Gymnasium, numpy, pytest and maturin for the tether_sim wheel (gym/);
# exports ORT_DYLIB_PATH and TETHER_PYTHON. With TETHER_WHEEL=1 it also builds
# the tether_sim wheel with maturin and installs it (the tests do not need it:
# they import the extension their own build makes, a second build saved).
if ! .venv/bin/python -c "import onnxruntime, onnx, zenoh, rosbags, gymnasium, numpy, pytest, maturin" 2>/dev/null; then
  python3 -m venv .venv
  .venv/bin/pip install --quiet --disable-pip-version-check \
    onnxruntime==1.31.1 onnx==1.23.2 eclipse-zenoh==1.10.2 rosbags==0.11.9 \
    gymnasium==1.4.0 numpy==2.4.6 pytest==9.2.0 maturin==1.16.0
fi
if [ "${TETHER_WHEEL:-}" = 1 ]; then
  # The dev profile into the workspace's target directory, so a rebuild after
  # a change is incremental; installed again every time, so nothing imports
  # a stale build.
  .venv/bin/maturin build --quiet --profile dev -i .venv/bin/python -m gym/Cargo.toml --out target/wheels/dev
  .venv/bin/pip install --quiet --disable-pip-version-check --no-deps --force-reinstall \
    target/wheels/dev/tether_sim-*.whl
fi
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  lib=$(ls .venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)
  export ORT_DYLIB_PATH="$PWD/$lib"
fi
export TETHER_PYTHON="${TETHER_PYTHON:-$PWD/.venv/bin/python}"
