#!/usr/bin/env bash
# The paper's strategy comparison (Tables II and III) on the committed data, in-process, with the
# shipped learned policies (`ppo`). EPISODES=1000 for the numbers in docs/RESULTS.md.
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config
build_release
EPISODES="${EPISODES:-100}"
log "ride-hailing: first-dispatch, fixed intervals, tuned rule, learned policy ($EPISODES episodes)"
"$RIDEMATCH_BIN" simulate --mode hailing --episodes "$EPISODES" \
  --policy first-dispatch --policy fixed:5 --policy fixed:15 --policy fixed:30 --policy fixed:60 --policy rule --policy ppo
log "ride-pooling: first-dispatch, fixed intervals, tuned rule, learned policy ($EPISODES episodes)"
"$RIDEMATCH_BIN" simulate --mode pooling --episodes "$EPISODES" \
  --policy first-dispatch --policy fixed:10 --policy fixed:20 --policy fixed:40 --policy fixed:80 --policy rule --policy ppo
