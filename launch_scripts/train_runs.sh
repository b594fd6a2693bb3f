#!/usr/bin/env bash
# Re-trains every committed paper.toml run under runs/ from its name and regenerates docs/paper-runs/RESULTS.md.
# A run that already has checkpoints/final.safetensors is skipped; an interrupted one resumes
# where it stopped (same command). Two runs train at a time (one per core).
#
#   launch_scripts/train_runs.sh              # everything (≈ 2.5 h on 2 cores)
#   launch_scripts/train_runs.sh hailing-pbrs-r1e5-s10 pooling-nopbrs-r1e5-s11   # just these
#
# Run names: <mode>-<pbrs|nopbrs>[-tc]-r1e5[-2880k]-s<seed>: reward scale 1e-5 (see docs/TRAINING.md,
# "Reward scale"), -tc = --terminal-cost on (not in the paper), 960,000 steps in hailing and
# 480,000 in pooling unless -2880k (the paper's budget).
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config python3-venv
ensure_torch
build_release full

ALL=()
for seed in 10 11 12; do
  for pbrs in pbrs nopbrs; do
    ALL+=("hailing-$pbrs-r1e5-s$seed" "hailing-$pbrs-r1e5-2880k-s$seed" "pooling-$pbrs-r1e5-s$seed")
  done
done
ALL+=(hailing-pbrs-tc-r1e5-s10 pooling-pbrs-tc-r1e5-s10)
RUNS=("${@:-${ALL[@]}}")

train_one() {
  local name="$1" mode pbrs tc seed steps
  [[ "$name" =~ ^(hailing|pooling)-(pbrs|nopbrs)(-tc)?-r1e5(-2880k)?-s([0-9]+)$ ]] || { echo "cannot parse run name $name" >&2; return 1; }
  mode="${BASH_REMATCH[1]}"; seed="${BASH_REMATCH[5]}"
  [[ "${BASH_REMATCH[2]}" == pbrs ]] && pbrs=on || pbrs=off
  [[ -n "${BASH_REMATCH[3]}" ]] && tc=on || tc=off
  if [[ -n "${BASH_REMATCH[4]}" ]]; then steps=2880000; elif [[ "$mode" == hailing ]]; then steps=960000; else steps=480000; fi
  if [[ -f "runs/$name/checkpoints/final.safetensors" ]]; then echo "$name: done, skipped" >&2; return 0; fi
  echo "$name: training $mode, PBRS $pbrs, terminal cost $tc, $steps steps, seed $seed" >&2
  "$RIDEMATCH_BIN" train --mode "$mode" --pbrs "$pbrs" --terminal-cost "$tc" --norm-reward false --reward-scale 1e-5 --total-timesteps "$steps" \
    --seed "$seed" --out "runs/$name" > "runs/$name.log" 2>&1 && rm -f "runs/$name.log"
}
export -f train_one
export RIDEMATCH_BIN
cd "$RIDEMATCH_ROOT"
printf '%s\n' "${RUNS[@]}" | xargs -P 2 -I{} bash -c 'train_one {}'
log "regenerating docs/paper-runs/RESULTS.md (1,000 held-out episodes per policy)"
"$RIDEMATCH_BIN" results --runs runs --out docs/paper-runs --episodes 1000
