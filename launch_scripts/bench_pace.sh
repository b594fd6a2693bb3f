#!/usr/bin/env bash
# Real-time pacing (a benchmark, not a test), in a private network namespace: the highest
# `--clock wall:FACTOR` at which no decision comes late, i.e. every tick of the window is decided
# within its 1/FACTOR wall seconds (`decisions_missed` = `late_decisions` = 0 in the world's
# counters), REPEAT (default 3) runs in a row. All four nodes run (matcher, match-maker with
# fixed:30, recorder, demand generator), as the service would; factors are tried from the
# fastest down, so the first clean one is the answer. Both modes, the default (`paper`) and the
# `day` scenario (15-min warm-up, 10-min window, drained).
#   REPEAT=3 bash launch_scripts/bench_pace.sh
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config util-linux iproute2
build_release
REPEAT="${REPEAT:-3}"
FACTORS="${FACTORS:-5000 2000 1000 500 200 100 50 20 10}"
in_private_netns "$0" "$@"
B="$RIDEMATCH_BIN"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
# One paced episode; prints "<missed> <late> <window ticks> <wall s>".
paced() { # $1 = mode, $2 = scenario, $3 = factor, $4 = run index
  "$B" node matcher --once >/dev/null 2>&1 & local m=$!
  "$B" node match-maker --policy fixed:30 >/dev/null 2>&1 & local p=$!
  "$B" node recorder --out "$TMP/bag-$1-$2-$3-$4" >/dev/null 2>&1 & local r=$!
  if ! "$B" node demand-generator --mode "$1" --scenario "$2" --episode "$4" --clock "wall:$3" \
      --with-recorder --json > "$TMP/world.json" 2> "$TMP/world.err"; then
    log "the episode failed: $(tail -n 3 "$TMP/world.err")"
    kill "$m" "$p" "$r" 2> /dev/null || true
    return 1
  fi
  wait "$m" "$p" "$r"
  rm -rf "$TMP/bag-$1-$2-$3-$4"
  python3 -c '
import json, sys
o = json.load(open(sys.argv[1]))["outcome"]
h = o["counters"]["handled"]
print(h.get("decisions_missed", 0), h.get("late_decisions", 0), o["metrics"]["ticks"], round(o["wall_s"], 2))
' "$TMP/world.json"
}
printf '%-8s %-8s %12s   %s\n' mode scenario "max factor" "first factor with late decisions (missed / late of window ticks, per run)"
for mode in hailing pooling; do
  for scenario in paper day; do
    best="-"; failed="-"
    for f in $FACTORS; do
      clean=1; runs=()
      for i in $(seq 1 "$REPEAT"); do
        read -r missed late ticks wall < <(paced "$mode" "$scenario" "$f" "$i")
        runs+=("$missed/$late of $ticks in ${wall}s")
        if [ "$missed" != 0 ] || [ "$late" != 0 ]; then clean=0; break; fi
      done
      if [ "$clean" = 1 ]; then best="$f"; break; fi
      failed="wall:$f: ${runs[*]}"
    done
    printf '%-8s %-8s %12s   %s\n' "$mode" "$scenario" "$best" "$failed"
  done
done
