#!/usr/bin/env bash
# A soak of fresh episodes (a benchmark, not a test): RUNS times, the four nodes start as new
# processes in a new private network namespace, run one recorded lockstep episode (default
# scenario, MODE default hailing, fixed:10, DURATION simulated seconds, default 1800) beside
# BUSY busy loops (default 2: the machine's two cores are contended), and stop. A run counts as
#   ok      every node exited 0, the world's metrics equal the in-process episode of its seed and
#           the bag is complete with those metrics;
#   healed  the same, and a node replaced its DDS participant on the way (participant_restarts);
#   failed  anything else; its logs (and, with CAPTURE=1, a tcpdump of its loopback) are kept.
# LOSSY=1 shapes the namespace's loopback with a token bucket (tc tbf: 4 mbit, 96 kB burst,
# 20 ms queue), which drops hundreds of datagrams per episode for the protocol to repair.
# KILL_LOOPS=<node> (matcher, match_maker, recorder or world) ends that node's DDS loops in every
# run as RustDDS alone would (RIDEMATCH_POLL_GUARD=off, then SIGSTOP for 3 s a second after the
# world started): a soak of the heal, which must then count every run as healed. A healed
# recorder's bag may hold a gap (the ticks it could not hear, recorded in its metadata): with
# KILL_LOOPS=recorder such a run is healed when the gap is the bag's only defect.
# EPISODE_SEEDS: run k is episode k of seed 1, so every run is a different episode.
#   RUNS=200 bash launch_scripts/bench_soak.sh
#   RUNS=50 LOSSY=1 bash launch_scripts/bench_soak.sh
#   RUNS=20 KILL_LOOPS=recorder CAPTURE=1 bash launch_scripts/bench_soak.sh
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config util-linux iproute2 tcpdump
build_release
RUNS="${RUNS:-200}" MODE="${MODE:-hailing}" DURATION="${DURATION:-1800}" BUSY="${BUSY:-2}"
LOSSY="${LOSSY:-0}" CAPTURE="${CAPTURE:-0}" KILL_LOOPS="${KILL_LOOPS:-}"
case "$KILL_LOOPS" in ""|matcher|match_maker|recorder|world) ;; *) log "KILL_LOOPS must be matcher, match_maker, recorder or world, not $KILL_LOOPS"; exit 2 ;; esac
B="$RIDEMATCH_BIN"
OUT="${OUT:-$(mktemp -d)}"
mkdir -p "$OUT"
log "soak: $RUNS fresh $MODE episodes of $DURATION s beside $BUSY busy loops$([ "$LOSSY" = 1 ] && echo ', on a lossy loopback')$([ -n "$KILL_LOOPS" ] && echo ", the $KILL_LOOPS's DDS loops ended in each"); runs in $OUT"
busy=()
for _ in $(seq 1 "$BUSY"); do (while :; do :; done) & busy+=($!); done
trap 'kill "${busy[@]}" 2>/dev/null || true' EXIT
"$B" simulate --mode "$MODE" --policy fixed:10 --duration "$DURATION" --episodes "$RUNS" --seed 1 \
  --split evaluation --per-episode --json > "$OUT/in_process.json"
netns_prefix
started=$SECONDS
for k in $(seq 0 $((RUNS - 1))); do
  D="$OUT/run-$k"
  mkdir -p "$D"
  # One episode in its own namespace (and PID namespace: nothing outlives it), bounded in time.
  timeout --kill-after=10 600 "${NS[@]}" --pid --fork --kill-child bash -c '
    set -u
    B=$1 D=$2 MODE=$3 DURATION=$4 K=$5 LOSSY=$6 CAPTURE=$7 KILL_LOOPS=$8
    guard() { if [ "$1" = "$KILL_LOOPS" ]; then echo RIDEMATCH_POLL_GUARD=off; fi; }
    ip link set lo up
    if [ "$LOSSY" = 1 ]; then tc qdisc add dev lo root tbf rate 4mbit burst 96kb latency 20ms; fi
    if [ "$CAPTURE" = 1 ]; then tcpdump -i lo -s 256 -w "$D/lo.pcap" 2> /dev/null & sleep 0.5; fi
    L="--idle-timeout 90"
    env $(guard matcher) "$B" node matcher --once --json $L > "$D/matcher.json" 2> "$D/matcher.err" & M=$!
    env $(guard match_maker) "$B" node match-maker --policy fixed:10 --match-timeout 10 --json $L \
      > "$D/match_maker.json" 2> "$D/match_maker.err" & P=$!
    env $(guard recorder) "$B" node recorder --out "$D/bag" --json $L > "$D/recorder.json" 2> "$D/recorder.err" & R=$!
    env $(guard world) "$B" node demand-generator --mode "$MODE" --duration "$DURATION" --seed 1 --episode "$K" \
      --with-recorder --decision-timeout 90 --json > "$D/world.json" 2> "$D/world.err" & W=$!
    if [ -n "$KILL_LOOPS" ]; then
      declare -A pid=([matcher]=$M [match_maker]=$P [recorder]=$R [world]=$W)
      for _ in $(seq 1 600); do grep -q "joined by its match_maker" "$D/world.err" 2> /dev/null && break; sleep 0.1; done
      sleep 1; kill -STOP "${pid[$KILL_LOOPS]}"; sleep 3; kill -CONT "${pid[$KILL_LOOPS]}"
    fi
    wait $W; echo "world $?" > "$D/rc"
    # The others end with the episode, or within their timeouts when it failed; no longer.
    ( sleep 120; kill $M $P $R 2> /dev/null ) & G=$!
    for p in matcher:$M match_maker:$P recorder:$R; do wait "${p#*:}"; echo "${p%%:*} $?" >> "$D/rc"; done
    kill $G 2> /dev/null || true
    if [ "$LOSSY" = 1 ]; then tc -s qdisc show dev lo > "$D/qdisc.txt"; fi
  ' soak "$B" "$D" "$MODE" "$DURATION" "$k" "$LOSSY" "$CAPTURE" "$KILL_LOOPS" > "$D/run.log" 2>&1 || echo "netns $?" >> "$D/rc"
  "$B" evaluate --bag "$D/bag" --json > "$D/eval.json" 2> "$D/eval.err" || true
  verdict=$(python3 - "$OUT" "$k" "$KILL_LOOPS" <<'PY'
import json, sys
from pathlib import Path
out, k, kill_loops = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
d = out / f"run-{k}"
expected = json.loads((out / "in_process.json").read_text())["results"][0]["episode_metrics"][k]
def last_json(name):
    lines = (d / name).read_text().splitlines() if (d / name).exists() else []
    return json.loads(lines[-1]) if lines else None
why = []
rcs = dict(l.split() for l in (d / "rc").read_text().splitlines()) if (d / "rc").exists() else {}
if any(v != "0" for v in rcs.values()) or len(rcs) < 4:
    why.append(f"exit codes {rcs}")
world = last_json("world.json")
if not world or world["outcome"]["metrics"] != expected:
    why.append("the world's metrics differ from in-process")
gap = ""
try:
    ev = json.loads((d / "eval.json").read_text())
    if ev["results"][0]["metrics"] != expected:
        why.append("the bag's metrics differ")
except Exception as e:
    err = (d / "eval.err").read_text() if (d / "eval.err").exists() else ""
    lines = [l.strip() for l in err.splitlines() if "are missing" in l]
    # A healed recorder continues its bag after the ticks it could not hear: a gap, and nothing else.
    if kill_loops == "recorder" and len(lines) == 1 and "not a complete, intact bag" in err and err.count("\n  ") == 1:
        gap = " (" + lines[0] + ")"
    else:
        why.append(f"the bag does not evaluate ({e.__class__.__name__})")
restarts = 0
for name, path in [("matcher", ["handled"]), ("match_maker", ["counters", "handled"]), ("recorder", ["counters", "handled"]), ("world", ["outcome", "counters", "handled"])]:
    v = last_json(f"{name}.json")
    for p in path:
        v = (v or {}).get(p, {})
    restarts += (v or {}).get("participant_restarts", 0) if isinstance(v, dict) else 0
print("failed " + "; ".join(why) if why else ("healed" + gap if restarts else "ok"))
PY
)
  echo "$verdict" > "$D/verdict"
  # On the shaped loopback: what the token bucket sent and dropped in this run.
  if [ -f "$D/qdisc.txt" ]; then
    grep -o 'Sent [0-9]* bytes [0-9]* pkt (dropped [0-9]*' "$D/qdisc.txt" | head -1 \
      | awk -v k="$k" '{print k, $4, $7}' >> "$OUT/drops.txt"
  fi
  case "$verdict" in
    ok) rm -rf "$D" ;;
    healed) rm -f "$D/lo.pcap" ;;
  esac
  printf '[soak] run %d/%d: %s\n' "$((k + 1))" "$RUNS" "$verdict" >&2
done
python3 - "$OUT" "$RUNS" "$((SECONDS - started))" <<'PY'
import sys
from pathlib import Path
out, n, took = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
counts = {"ok": 0, "healed": 0, "failed": 0}
failed = []
for k in range(n):
    v = (out / f"run-{k}" / "verdict")
    verdict = v.read_text().strip() if v.exists() else "ok"
    key = verdict.split()[0]
    counts[key] += 1
    if key == "failed":
        failed.append(f"  run {k}: {verdict[7:]} ({out / f'run-{k}'})")
print(f"{n} runs: {counts['ok']} ok, {counts['healed']} healed, {counts['failed']} failed ({took} s, {took / n:.1f} s a run)")
drops = out / "drops.txt"
if drops.exists():
    rows = [l.split() for l in drops.read_text().splitlines() if l.strip()]
    sent = sum(int(r[1]) for r in rows)
    dropped = sum(int(r[2].rstrip(",")) for r in rows)
    print(f"the token bucket sent {sent} datagrams in {len(rows)} runs and dropped {dropped} ({dropped / len(rows):.0f} a run)")
print("\n".join(failed))
PY
