# Sourced by run.sh and tether_runs.sh.
# timed LABEL CMD...: runs CMD, then appends "date<TAB>LABEL<TAB>seconds" to $TIMES.
timed() {
  local label=$1 start
  shift
  start=$(date +%s.%N)
  "$@"
  printf '%s\t%s\t%s s\n' "$(date -Iseconds)" "$label" \
    "$(awk -v a="$start" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')" >> "$TIMES"
}
