#!/usr/bin/env bash
# Benchmarks side by side with SciPy / networkx on the same instances (see `ridematch bench --help`).
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config python3-venv
ensure_venv "$RIDEMATCH_ROOT/tests/python/requirements-bench.txt"
build_release full
"$RIDEMATCH_BIN" bench --reference "$VENV/bin/python" "$@"
# The headroom benchmark: wall time of `headroom` on 100 episodes of `day` (grid, hindsight and the
# lookahead on all 100), both modes. HEADROOM=0 skips it.
if [ "${HEADROOM:-1}" != 0 ]; then
  for mode in hailing pooling; do
    out=$("$RIDEMATCH_BIN" headroom --scenario day --mode "$mode" --episodes 100 --lookahead-episodes 100)
    echo "${out%%$'\n'*}"
  done
fi
# Start-up: commands and nodes until ready (launch_scripts/bench_startup.py), in a private
# network namespace so the nodes' discovery stays on this machine. STARTUP=0 skips it.
if [ "${STARTUP:-1}" != 0 ]; then
  netns_prefix
  "${NS[@]}" bash -c "ip link set lo up && python3 '$RIDEMATCH_ROOT/launch_scripts/bench_startup.py' '$RIDEMATCH_BIN'"
fi
