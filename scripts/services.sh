#!/usr/bin/env bash
# Sourced by scripts/test.sh: installs (Debian packages) and starts what the
# portal's tests need beyond Rust, then exports where to find it:
# - PostgreSQL: a private cluster on 127.0.0.1:${TETHER_PG_PORT:-55432}, trust
#   auth for the local `tether` superuser, data in ${TETHER_PG_DIR:-/tmp/tether-pg};
#   DATABASE_URL points at it (the #[sqlx::test] PostgreSQL tests need it);
# - headless Chromium and its chromedriver (the browser end-to-end test);
# - ffmpeg (rendering episodes to video);
# - fonts-dejavu-core (the dashboard's SVG figures measure their labels with it).
# Starting twice is harmless: a running cluster is reused.

need=()
command -v chromium > /dev/null || need+=(chromium)
command -v chromedriver > /dev/null || need+=(chromium-driver)
command -v ffmpeg > /dev/null || need+=(ffmpeg)
[ -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || [ -n "${TETHER_FONT:-}" ] || need+=(fonts-dejavu-core)
ls -d /usr/lib/postgresql/*/bin > /dev/null 2>&1 || need+=(postgresql)
source scripts/apt.sh
ensure_debian_packages ${need[@]+"${need[@]}"}

pg_bin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)
pg_dir=${TETHER_PG_DIR:-/tmp/tether-pg}
pg_port=${TETHER_PG_PORT:-55432}
as_pg() {
  if [ "$(id -u)" -eq 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}
if ! as_pg "$pg_bin/pg_ctl" -D "$pg_dir" status > /dev/null 2>&1; then
  if [ ! -f "$pg_dir/PG_VERSION" ]; then
    mkdir -p "$pg_dir"
    [ "$(id -u)" -eq 0 ] && chown postgres "$pg_dir"
    as_pg "$pg_bin/initdb" -D "$pg_dir" -A trust -U tether > /dev/null
  fi
  as_pg "$pg_bin/pg_ctl" -D "$pg_dir" -l "$pg_dir/server.log" -w \
    -o "-p $pg_port -k $pg_dir -c listen_addresses=127.0.0.1 -c max_connections=300" start > /dev/null
fi
export DATABASE_URL="postgres://tether@127.0.0.1:$pg_port/postgres"
export CHROMEDRIVER="${CHROMEDRIVER:-$(command -v chromedriver)}"
export CHROMIUM="${CHROMIUM:-$(command -v chromium)}"
