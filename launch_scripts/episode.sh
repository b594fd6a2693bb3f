#!/usr/bin/env bash
# One episode over ROS 2 (DDS): the matcher, match_maker, recorder and demand_generator nodes as
# four processes, recorded to <bags-dir>/<run-id>/, then evaluated from the bag alone.
#
#   launch_scripts/episode.sh [--mode hailing|pooling] [--policy SPEC] [--seed N] [--episode I]
#                             [--run-id ID] [--bags-dir DIR] [--replay-policy SPEC]... [--isolated]
#                             [--check-in-process] [--live ADDR:PORT]
#
# --isolated runs the four nodes in a private network namespace (needs root or user namespaces):
#   nothing outside can see or disturb them. Without it they still bind to loopback only.
# --check-in-process also runs `ridematch simulate` on the same seed and fails unless the
#   distributed run's metrics are exactly equal.
# --live ADDR:PORT (or PORT, on 127.0.0.1) streams the episode to Foxglove / Lichtblick while it
#   runs (the recorder's live view, docs/ROS.md "Foxglove"); the episode is then paced at
#   RIDEMATCH_LIVE_SPEED× real time (default 10) so that there is something to watch. Not with
#   --isolated: a viewer outside the private namespace could not reach it.
# Extra node options go in RIDEMATCH_NODE_ARGS (e.g. "--domain-id 7 --service-mapping cyclone").
source "$(dirname "$0")/setup.sh"

MODE=hailing POLICY=ppo SEED=1 EPISODE=0 RUN_ID="" BAGS_DIR="$RIDEMATCH_ROOT/bags" ISOLATED=0 CHECK=0 LIVE=""
REPLAY=()
while [ $# -gt 0 ]; do
  case "$1" in
    --mode) MODE="$2"; shift 2 ;;
    --policy) POLICY="$2"; shift 2 ;;
    --seed) SEED="$2"; shift 2 ;;
    --episode) EPISODE="$2"; shift 2 ;;
    --run-id) RUN_ID="$2"; shift 2 ;;
    --bags-dir) BAGS_DIR="$2"; shift 2 ;;
    --replay-policy) REPLAY+=(--replay-policy "$2"); shift 2 ;;
    --isolated) ISOLATED=1; shift ;;
    --check-in-process) CHECK=1; shift ;;
    --live) LIVE="$2"; shift 2 ;;
    --in-namespace) IN_NS=1; shift ;;
    *) echo "episode.sh: unknown option $1 (see the header of this script)" >&2; exit 2 ;;
  esac
done
if [ -n "$LIVE" ] && [ "$ISOLATED" = 1 ]; then
  echo "episode.sh: --live with --isolated: no viewer outside the private namespace could reach the live view; drop --isolated (the nodes still bind loopback only)" >&2
  exit 2
fi
[ -n "$RUN_ID" ] || RUN_ID="$MODE-$(date -u +%Y%m%dT%H%M%SZ)-s$SEED-e$EPISODE"

if [ "$ISOLATED" = 1 ] && [ "${IN_NS:-0}" != 1 ]; then
  ensure_apt build-essential pkg-config util-linux iproute2
  build_release
  # Re-run this script inside a new network namespace with only loopback up.
  args=(--mode "$MODE" --policy "$POLICY" --seed "$SEED" --episode "$EPISODE" --run-id "$RUN_ID" --bags-dir "$BAGS_DIR" "${REPLAY[@]}" --in-namespace)
  [ "$CHECK" = 1 ] && args+=(--check-in-process)
  netns_prefix
  if "${NS[@]}" true 2>/dev/null; then
    exec "${NS[@]}" bash "$0" "${args[@]}"
  fi
  log "no private network namespace here (${NS[*]} failed): running on the host's loopback instead"
fi
if [ "${IN_NS:-0}" = 1 ]; then
  ip link set lo up   # the parent already built everything
else
  ensure_apt build-essential pkg-config
  build_release
fi

LOGS="$BAGS_DIR/$RUN_ID.logs"
mkdir -p "$LOGS"
NODE_ARGS=(${RIDEMATCH_NODE_ARGS:-})
RECORDER_ARGS=() WORLD_ARGS=()
if [ -n "$LIVE" ]; then
  RECORDER_ARGS=(--live "$LIVE" --live-page)
  WORLD_ARGS=(--clock "wall:${RIDEMATCH_LIVE_SPEED:-10}")
  url="$LIVE"; [[ "$LIVE" =~ ^[0-9]+$ ]] && url="127.0.0.1:$LIVE"
  log "live view on ws://$url — in Foxglove or Lichtblick: Open connection → Foxglove WebSocket → that URL (layout: docs/foxglove/ridematch-layout.json); in a browser: http://$url/"
fi
log "episode $RUN_ID: ride-$MODE, policy $POLICY, seed $SEED episode $EPISODE (logs in $LOGS)"
pids=()
"$RIDEMATCH_BIN" node matcher --once "${NODE_ARGS[@]}" >"$LOGS/matcher.log" 2>&1 & pids+=($!)
"$RIDEMATCH_BIN" node match-maker --policy "$POLICY" "${NODE_ARGS[@]}" >"$LOGS/match_maker.log" 2>&1 & pids+=($!)
"$RIDEMATCH_BIN" node recorder --out "$BAGS_DIR/$RUN_ID" "${RECORDER_ARGS[@]}" "${NODE_ARGS[@]}" >"$LOGS/recorder.log" 2>&1 & pids+=($!)
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; }
trap cleanup EXIT
status=0
"$RIDEMATCH_BIN" node demand-generator --mode "$MODE" --seed "$SEED" --episode "$EPISODE" --run-id "$RUN_ID" \
  --with-recorder --json "${WORLD_ARGS[@]}" "${NODE_ARGS[@]}" >"$LOGS/demand_generator.json" 2>"$LOGS/demand_generator.log" || status=$?
for p in "${pids[@]}"; do wait "$p" || status=$?; done
trap - EXIT
if [ "$status" -ne 0 ]; then
  log "a node failed (exit $status); its log:"
  tail -n 5 "$LOGS"/*.log >&2
  exit "$status"
fi
python3 - "$LOGS/demand_generator.json" <<'PY' >&2
import json, sys
o = json.load(open(sys.argv[1]))["outcome"]
print(f"[ridematch] {o['metrics']['ticks']} ticks over DDS in {o['wall_s']:.2f} s wall; rejected inputs: {sum(o['counters']['rejected'].values())}")
PY
"$RIDEMATCH_BIN" evaluate --bag "$BAGS_DIR/$RUN_ID" "${REPLAY[@]}"

if [ "$CHECK" = 1 ]; then
  "$RIDEMATCH_BIN" simulate --mode "$MODE" --policy "$POLICY" --episodes 1 --seed "$SEED" --json --per-episode >"$LOGS/in_process.json"
  "$RIDEMATCH_BIN" evaluate --bag "$BAGS_DIR/$RUN_ID" --json >"$LOGS/evaluate.json"
  python3 - "$LOGS/in_process.json" "$LOGS/evaluate.json" "$LOGS/demand_generator.json" "$EPISODE" <<'PY'
import json, sys
sim = json.load(open(sys.argv[1]))
ev = json.load(open(sys.argv[2]))
live = json.load(open(sys.argv[3]))["outcome"]["metrics"]
if int(sys.argv[4]) != 0:
    sys.exit("--check-in-process compares with simulate's first episode: use --episode 0")
inproc = sim["results"][0]["episode_metrics"][0]
bag = ev["results"][0]["metrics"]
bad = [f for f in inproc if not (inproc[f] == live.get(f) == bag.get(f))]
if bad:
    sys.exit(f"in-process and distributed runs differ in {bad}: {[(inproc[f], live.get(f), bag.get(f)) for f in bad]}")
print(f"[ridematch] equal, all {len(inproc)} metric fields: in-process `simulate` = live distributed run = metrics from the bag")
PY
fi
