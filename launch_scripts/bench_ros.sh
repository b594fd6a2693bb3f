#!/usr/bin/env bash
# ROS 2 benchmarks (not tests), in a private network namespace:
#   1. wall time of one 600-s episode over DDS, with and without the recorder (REPEAT runs each);
#   2. MatchBatch round-trip latency on the pools real policies build, against the in-process solve.
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config util-linux iproute2
build_release
REPEAT="${REPEAT:-5}"
if [ "${IN_NS:-0}" != 1 ]; then
  if [ "$(id -u)" -eq 0 ]; then NS=(unshare -n); else NS=(unshare -rn); fi
  IN_NS=1 REPEAT="$REPEAT" exec "${NS[@]}" bash "$0" "$@"
fi
ip link set lo up
B="$RIDEMATCH_BIN"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
episode() { # $1 = mode, $2 = with recorder (0/1), $3 = run index
  local pids=()
  "$B" node matcher --once >/dev/null 2>&1 & pids+=($!)
  "$B" node match-maker --policy fixed:30 >/dev/null 2>&1 & pids+=($!)
  local rec=()
  if [ "$2" = 1 ]; then "$B" node recorder --out "$TMP/bag-$1-$3" >/dev/null 2>&1 & pids+=($!); rec=(--with-recorder); fi
  "$B" node demand-generator --mode "$1" "${rec[@]}" --json 2>/dev/null | python3 -c 'import json,sys; print(json.load(sys.stdin)["outcome"]["wall_s"])'
  wait "${pids[@]}"
}
log "600-s episodes over DDS (fixed:30), $REPEAT runs each; wall time from the first tick to the confirmed end"
for mode in hailing pooling; do
  for rec in 0 1; do
    times=()
    for i in $(seq 1 "$REPEAT"); do times+=("$(episode "$mode" "$rec" "$i")"); done
    python3 - "$mode" "$rec" "${times[@]}" <<'PY'
import statistics, sys
mode, rec, ts = sys.argv[1], sys.argv[2] == "1", [float(x) for x in sys.argv[3:]]
print(f"{mode:<8} {'with recorder' if rec else 'no recorder':<14} median {statistics.median(ts):.3f} s  (min {min(ts):.3f}, max {max(ts):.3f}, n={len(ts)})")
PY
  done
done
log "MatchBatch round trips (matcher in its own process)"
"$B" node matcher >/dev/null 2>&1 & M=$!
"$B" node bench-matcher --calls "${CALLS:-200}"
kill "$M"
