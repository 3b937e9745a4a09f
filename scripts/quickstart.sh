#!/usr/bin/env bash
# The quick start: sets up what it needs beyond Rust (scripts/venv.sh for the
# onnxruntime library; ffmpeg and a font from Debian if missing, as root), then
# `server quickstart`: trains TD3+OE against DWA for a short budget with
# in-process workers, evaluates it and DWA on the same seeded episodes,
# renders the study's three scenarios for both, creates a demo study, and
# serves the zenoh policy server, a demo robot and the portal (dashboard and
# study) on 127.0.0.1 until Ctrl-C. Everything goes to demo/ (SQLite file,
# runs, models, videos). Arguments go to `server quickstart` (--help lists them).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
need=()
command -v ffmpeg > /dev/null || need+=(ffmpeg)
[ -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || [ -n "${TETHER_FONT:-}" ] || need+=(fonts-dejavu-core)
source scripts/apt.sh
ensure_debian_packages ${need[@]+"${need[@]}"}
# The `quickstart` profile (Cargo.toml): release at opt-level 1, the cheaper
# cold build. cargo run: the binary is found wherever CARGO_TARGET_DIR puts it.
exec cargo run --profile quickstart -p server -- quickstart "$@"
