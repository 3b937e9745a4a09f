# Sourced by the scripts that train, evaluate and render (table1.sh,
# teb_evals.sh, shield_evals.sh, gmax2_evals.sh, transfer.sh,
# clinic_videos.sh); not run by itself.

# release_bin PKG...: sets `bin` to the directory of the release binaries.
# TETHER_BIN names one already built (no build then); by default the packages
# (`-p NAME` ...) are built into target/release.
release_bin() {
    bin=${TETHER_BIN:-target/release}
    [ -n "${TETHER_BIN:-}" ] || cargo build --release "$@"
}

# timed_eval OUT NAME ARGS...: `sim_worker eval ARGS` on Table I's 100 paired
# episodes (seed 1) with two threads, into OUT/NAME, its Table I in
# OUT/NAME.summary.json and OUT/NAME.txt, its wall time appended to
# OUT/times.log. Needs release_bin first.
timed_eval() {
    local out=$1 name=$2 t0
    shift 2
    t0=$(date +%s)
    "$bin/sim_worker" eval --episodes 100 --seed 1 --threads 2 "$@" \
        --out "$out/$name" --summary-json "$out/$name.summary.json" > "$out/$name.txt"
    echo "$(date -u +%FT%TZ) $name wall=$(( $(date +%s) - t0 ))s" >> "$out/times.log"
}
