#!/usr/bin/env bash
# The main job: one 600-s ride-hailing and one ride-pooling episode over ROS 2 (DDS) with the
# shipped learned policy, each recorded to bags/<run-id>/ and evaluated from the bag, with the
# recorded demand replayed through the baselines, and checked equal to the in-process simulation.
# The nodes run in a private network namespace (nothing leaves this machine).
# For the paper's 100-episode tables instead: launch_scripts/tables.sh
set -euo pipefail
HERE="$(dirname "$0")"
bash "$HERE/episode.sh" --isolated --check-in-process --mode hailing --policy ppo \
  --replay-policy first-dispatch --replay-policy fixed:15 --replay-policy fixed:30 --replay-policy rule
bash "$HERE/episode.sh" --isolated --check-in-process --mode pooling --policy ppo \
  --replay-policy first-dispatch --replay-policy fixed:20 --replay-policy fixed:40 --replay-policy rule
