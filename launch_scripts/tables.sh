#!/usr/bin/env bash
# The paper's strategy comparison (Tables II and III) on the committed data, in-process, with the
# shipped learned policies (`ppo`), on the `paper` and `day` scenarios: `ridematch reproduce`.
# EPISODES=1000 for the paper's size.
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config
build_release
"$RIDEMATCH_BIN" reproduce --scenario paper --scenario day --episodes "${EPISODES:-100}" "$@"
