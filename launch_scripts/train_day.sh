#!/usr/bin/env bash
# Trains the day.toml grid behind docs/RESULTS.md, both modes, seeds 1–3: the extended
# observation with PBRS on and off (does shaping help?) and the paper's observation with PBRS on
# (the ablation), each at the paper's budget (2,880,000 steps) and the defaults (scored reward,
# normalised rewards). Runs go to runs/day/<name>; one that already has
# checkpoints/final.safetensors is skipped, an interrupted one resumes exactly where its last
# resume state was (same command). Runs train one after the other, each on both cores.
#
#   launch_scripts/train_day.sh                                  # the whole grid (≈ 4 h)
#   launch_scripts/train_day.sh hailing-ext-pbrs-s1 pooling-paper-nopbrs-s2   # just these
#
# Run names: <mode>-<paper|ext>-<pbrs|nopbrs>-s<seed> (any combination trains; the grid is these).
# RIDEMATCH_TRAIN_BIN=path uses that binary instead of building one (e.g. a copy, so that a
# rebuild during the hours of training cannot replace the running executable).
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config python3-venv
ensure_torch
if [[ -z "${RIDEMATCH_TRAIN_BIN:-}" ]]; then
  build_release full
  RIDEMATCH_TRAIN_BIN="$RIDEMATCH_BIN"
fi

ALL=()
for seed in 1 2 3; do
  for config in ext-pbrs ext-nopbrs paper-pbrs; do
    for mode in hailing pooling; do
      ALL+=("$mode-$config-s$seed")
    done
  done
done
RUNS=("${@:-${ALL[@]}}")

cd "$RIDEMATCH_ROOT"
mkdir -p runs/day
for name in "${RUNS[@]}"; do
  [[ "$name" =~ ^(hailing|pooling)-(paper|ext)-(pbrs|nopbrs)-s([0-9]+)$ ]] || { echo "cannot parse run name $name" >&2; exit 1; }
  mode="${BASH_REMATCH[1]}"; seed="${BASH_REMATCH[4]}"
  [[ "${BASH_REMATCH[2]}" == ext ]] && features=extended || features=paper
  [[ "${BASH_REMATCH[3]}" == pbrs ]] && pbrs=on || pbrs=off
  if [[ -f "runs/day/$name/checkpoints/final.safetensors" ]]; then log "$name: done, skipped"; continue; fi
  log "$name: training $mode on day.toml, $features observation, PBRS $pbrs, seed $seed"
  "$RIDEMATCH_TRAIN_BIN" train --scenario day --mode "$mode" --features "$features" --pbrs "$pbrs" --checkpoint-every 250 \
    --seed "$seed" --out "runs/day/$name" 2> "runs/day-$name.log" && rm -f "runs/day-$name.log"
done
