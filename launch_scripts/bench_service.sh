#!/usr/bin/env bash
# The four nodes as long-running processes (a benchmark, not a test), in a private network
# namespace: one matcher, match-maker and recorder serve EPISODES (default 100) episodes that the
# demand generator runs back to back (default scenario, MODE default hailing, policy fixed:30).
# Prints each node's resident memory and heap in use after episodes 1, 10, 100, 300, 600 and
# EPISODES (and the growth per episode over the second half), and checks that every
# bag evaluates (`ridematch evaluate`) to the in-process metrics of the same seed (`simulate`).
#   EPISODES=100 MODE=hailing bash launch_scripts/bench_service.sh
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config util-linux iproute2
build_release
EPISODES="${EPISODES:-100}"
MODE="${MODE:-hailing}"
in_private_netns "$0" "$@"
B="$RIDEMATCH_BIN"
TMP="$(mktemp -d)"
# Kept when something fails, for its logs.
trap 'if [ $? -eq 0 ]; then rm -rf "$TMP"; else log "logs and bags kept in $TMP"; fi' EXIT
log "$EPISODES $MODE episodes (default scenario, fixed:30) through four long-running nodes"
"$B" node matcher 2> "$TMP/matcher.err" & M=$!
"$B" node match-maker --policy fixed:30 --episodes "$EPISODES" 2> "$TMP/match_maker.err" & P=$!
"$B" node recorder --bags-dir "$TMP/bags" --episodes "$EPISODES" --json > "$TMP/recorder.json" 2> "$TMP/recorder.err" & R=$!
start=$(date +%s.%N)
"$B" node demand-generator --mode "$MODE" --seed 1 --episode 0 --episodes "$EPISODES" --run-id svc \
  --with-recorder --json > "$TMP/world.json" 2> "$TMP/world.err" || { tail -n 20 "$TMP"/*.err; exit 1; }
wait "$P" "$R"
kill "$M"; wait "$M" 2> /dev/null || true
log "all episodes done in $(python3 -c "import sys,time; print(f'{time.time() - float(sys.argv[1]):.1f}')" "$start") s wall; evaluating $EPISODES bags and the in-process episodes"
"$B" simulate --mode "$MODE" --policy fixed:30 --episodes "$EPISODES" --seed 1 --split evaluation --per-episode --json > "$TMP/in_process.json"
for k in $(seq 0 $((EPISODES - 1))); do
  "$B" evaluate --bag "$TMP/bags/svc-e$k" --json > "$TMP/eval-$k.json"
done
python3 - "$TMP" "$EPISODES" <<'PY'
import json, re, sys
from pathlib import Path
tmp, n = Path(sys.argv[1]), int(sys.argv[2])
world = [json.loads(l) for l in (tmp / "world.json").read_text().splitlines()]
recorder = [json.loads(l) for l in (tmp / "recorder.json").read_text().splitlines()]
expected = json.loads((tmp / "in_process.json").read_text())["results"][0]["episode_metrics"]
def logged(name, pattern):
    return [float(m) for m in re.findall(pattern, (tmp / f"{name}.err").read_text())]
rss = {
    "demand_generator": [w["rss_mb"] for w in world],
    "match_maker": logged("match_maker", r"\[match_maker\] episode .*RSS (\S+) MB"),
    "matcher": logged("matcher", r"serving on \(RSS (\S+) MB"),
    "recorder": [r["rss_mb"] for r in recorder],
}
# What the allocator has handed out and not had back: growth here is memory something holds.
heap = {
    "demand_generator": [w["heap_mb"] for w in world],
    "match_maker": logged("match_maker", r"\[match_maker\] episode .*\(heap (\S+) MB\)"),
    "matcher": logged("matcher", r"serving on \(RSS \S+ MB, heap (\S+) MB\)"),
    "recorder": [r["heap_mb"] for r in recorder],
}
bad = []
for k in range(n):
    ev = json.loads((tmp / f"eval-{k}.json").read_text())
    got = ev["results"][0]["metrics"]
    live = world[k]["outcome"]["metrics"]
    if live != expected[k]:
        bad.append(f"episode {k}: live metrics differ from in-process")
    if got != expected[k]:
        bad.append(f"episode {k}: the bag evaluates differently from in-process")
    if not recorder[k]["complete"]:
        bad.append(f"episode {k}: bag incomplete")
marks = sorted({i for i in (1, 10, 100, 300, 600, n) if i <= n})
# Flat means: once the DDS histories are full (within the first ~100 episodes), no growth. The
# growth is the least-squares slope over the episodes from `since` on: a single episode's value
# is one point of a saw-tooth (the heap swings by several MB within an episode).
since = n // 2 if n >= 200 else 1
growth = f"MB/ep {since}-{n}"
def slope(v):
    xs = range(len(v))
    mx, my = (len(v) - 1) / 2, sum(v) / len(v)
    return sum((x - mx) * (y - my) for x, y in zip(xs, v)) / sum((x - mx) ** 2 for x in xs)
for what, table in (("RSS", rss), ("heap", heap)):
    print(f"{'node':<17}" + "".join(f"{what + ' after ep ' + str(i):>19}" for i in marks) + f"{growth:>16}")
    for node, values in table.items():
        cells = "".join(f"{(f'{values[i - 1]:.1f} MB' if len(values) >= i else '-'):>19}" for i in marks)
        growth_cell = f"{slope(values[since - 1:n]):+.4f}" if len(values) >= n and n - since >= 2 else "-"
        print(f"{node:<17}{cells}{growth_cell:>16}")
print(f"{n - len({b.split(':')[0] for b in bad})} of {n} episodes: live metrics = bag = in-process")
for b in bad:
    print("  " + b)
sys.exit(1 if bad else 0)
PY
