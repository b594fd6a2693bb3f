#!/usr/bin/env bash
# ROS 2 benchmarks (not tests), in a private network namespace:
#   1. wall time of one 600-s episode over DDS, with and without the recorder (REPEAT runs each),
#      plain and with DDS Security (a keystore made by keystore.sh: authenticated, encrypted);
#   2. MatchBatch round-trip latency on the pools real policies build, against the in-process solve.
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config util-linux iproute2
build_release
REPEAT="${REPEAT:-5}"
in_private_netns "$0" "$@"
B="$RIDEMATCH_BIN"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
RIDEMATCH_BIN="$B" bash "$RIDEMATCH_ROOT/launch_scripts/keystore.sh" "$TMP/keystore" > /dev/null
episode() { # $1 = mode, $2 = with recorder (0/1), $3 = run index, $4 = secured (0/1)
  local pids=() sec=()
  if [ "${4:-0}" = 1 ]; then sec=(--keystore "$TMP/keystore"); fi
  "$B" node matcher --once "${sec[@]}" >/dev/null 2>&1 & pids+=($!)
  "$B" node match-maker --policy fixed:30 "${sec[@]}" >/dev/null 2>&1 & pids+=($!)
  local rec=()
  if [ "$2" = 1 ]; then "$B" node recorder --out "$TMP/bag-$1-$3-$4" "${sec[@]}" >/dev/null 2>&1 & pids+=($!); rec=(--with-recorder); fi
  if ! "$B" node demand-generator --mode "$1" "${rec[@]}" "${sec[@]}" --json > "$TMP/world.json" 2> "$TMP/world.err"; then
    log "the episode failed: $(tail -n 3 "$TMP/world.err")"
    kill "${pids[@]}" 2> /dev/null || true
    return 1
  fi
  python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["outcome"]["wall_s"])' "$TMP/world.json"
  wait "${pids[@]}"
}
log "600-s episodes over DDS (fixed:30), $REPEAT runs each; wall time from the first tick to the confirmed end"
for mode in hailing pooling; do
  for rec in 0 1; do
    for secured in 0 1; do
      times=()
      # Plain and secured runs alternate, so both see the same machine load.
      for i in $(seq 1 "$REPEAT"); do times+=("$(episode "$mode" "$rec" "$i" "$secured")"); done
      python3 - "$mode" "$rec" "$secured" "${times[@]}" <<'PY'
import statistics, sys
mode, rec, sec, ts = sys.argv[1], sys.argv[2] == "1", sys.argv[3] == "1", [float(x) for x in sys.argv[4:]]
print(f"{mode:<8} {'with recorder' if rec else 'no recorder':<14} {'secured' if sec else 'plain':<8} median {statistics.median(ts):.3f} s  (min {min(ts):.3f}, max {max(ts):.3f}, n={len(ts)})")
PY
    done
  done
done
log "MatchBatch round trips (matcher in its own process)"
"$B" node matcher >/dev/null 2>&1 & M=$!
"$B" node bench-matcher --calls "${CALLS:-200}"
kill "$M"
