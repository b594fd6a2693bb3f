#!/usr/bin/env bash
# RustDDS 0.14.3 and 0.15.1 (with and without ridematch's epoll guard) on one probe
# (tests/probes/eintr): a writer at 100 Hz, a reliable reader in another process that is
# stopped with SIGSTOP for PAUSE seconds (default: 3, then 60) and continued; prints the
# samples the reader took each second. A private network namespace with multicast on its
# loopback (RustDDS 0.14.3 finds no peer on a loopback without it: LO_MULTICAST=0 shows that).
#   bash launch_scripts/bench_eintr.sh
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config util-linux iproute2
WORK="${WORK:-$CARGO_TARGET_DIR/eintr-probe}"
mkdir -p "$WORK"
build() { # version, features -> path of the binary
  local dir="$WORK/$1${2:+-$2}"
  mkdir -p "$dir"
  cp -r "$RIDEMATCH_ROOT/tests/probes/eintr/src" "$dir/"
  sed "s/RUSTDDS_VERSION/$1/" "$RIDEMATCH_ROOT/tests/probes/eintr/Cargo.toml" > "$dir/Cargo.toml"
  (cd "$dir" && CARGO_TARGET_DIR="$dir/target" cargo build --release -q ${2:+--features $2} >&2)
  echo "$dir/target/release/eintr-probe"
}
run() { # binary, pause seconds, seconds watched after SIGCONT
  local d; d=$(mktemp -d)
  (cd "$d" && unshare -n --pid --fork --kill-child bash -c '
    set -e
    ip link set lo up
    if [ "$4" != 0 ]; then ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo; fi
    "$1" sub > sub.out 2> /dev/null & S=$!
    "$1" pub > /dev/null 2>&1 & W=$!
    sleep 3; kill -STOP $S; sleep "$2"; kill -CONT $S; sleep "$3"
    kill $S $W' probe "$1" "$2" "$3" "${LO_MULTICAST:-1}")
  tr '\n' ' ' < "$d/sub.out"; rm -rf "$d"
}
for pause in ${PAUSE:-3 60}; do
  after=$([ "$pause" -gt 30 ] && echo 45 || echo 15)
  for variant in "0.14.3 -" "0.15.1 -" "0.15.1 guard"; do
    set -- $variant
    features=$([ "$2" = guard ] && echo guard || true)
    bin=$(build "$1" "$features")
    log "RustDDS $1${features:+ + our guard}, stopped $pause s: samples it took each second (stopped after the 3rd): $(run "$bin" "$pause" "$after")"
  done
done
