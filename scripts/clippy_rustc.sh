#!/bin/sh
# rustc for Tether's own crates in CI, as cargo's RUSTC_WORKSPACE_WRAPPER:
# clippy-driver (rustc with clippy's lints registered) with every warning an
# error. CI's one test build then lints what `cargo clippy --workspace
# --all-targets -- -D warnings` lints (libraries, their unit tests, binaries,
# integration tests, examples and build scripts; the workspace has no
# benches), without `cargo clippy`'s second, check-only pass over every
# dependency, which cost a cold CI run about 9 minutes. Dependencies are
# compiled by plain rustc either way. cargo calls this as
# `clippy_rustc.sh <rustc> <args...>`, which is how clippy-driver is called.
exec "${CLIPPY_DRIVER:?CLIPPY_DRIVER: the toolchain clippy-driver}" "$@" -D warnings
