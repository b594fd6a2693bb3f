#!/usr/bin/env bash
# The lean install as a newcomer gets it: `cargo install --path .` (default features: the nodes,
# no torch), then the installed binary run from an unrelated directory, with an empty home, no
# RIDEMATCH_DATA and no checkout to lean on. Run by launch_scripts/test.sh after `cargo test`.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
CHECKOUT_BIN="${CARGO_TARGET_DIR:-$ROOT/target}/release/ridematch"
fail() { echo "install_check: $*" >&2; exit 1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# The checkout binary's answer first (it is replaced by the lean build below).
RIDEMATCH_DATA="$ROOT/data" "$CHECKOUT_BIN" simulate --mode pooling --policy ppo --policy fixed:20 \
  --episodes 2 --seed 5 --json > "$tmp/expected.json"
RIDEMATCH_DATA="$ROOT/data" "$CHECKOUT_BIN" match "$ROOT/tests/fixtures/batch_pooling.json" > "$tmp/expected_match.json"

cargo install --quiet --locked --path "$ROOT" --root "$tmp/prefix"
bin="$tmp/prefix/bin/ridematch"
if ldd "$bin" | grep -qi torch; then fail "the default install links libtorch"; fi

mkdir -p "$tmp/elsewhere" "$tmp/home"
run() { (cd "$tmp/elsewhere" && env -u RIDEMATCH_DATA -u RIDEMATCH_CACHE -u XDG_CACHE_HOME HOME="$tmp/home" "$bin" "$@"); }
run topics > /dev/null
run simulate --mode pooling --policy ppo --policy fixed:20 --episodes 2 --seed 5 --json > "$tmp/got.json"
cmp -s "$tmp/expected.json" "$tmp/got.json" || fail "the installed binary simulates differently from the checkout"
run match "$ROOT/tests/fixtures/batch_pooling.json" > "$tmp/got_match.json"
cmp -s "$tmp/expected_match.json" "$tmp/got_match.json" || fail "the installed binary matches differently"
ls -d "$tmp/home/.cache/ridematch/data-"* > /dev/null || fail "the embedded data was not unpacked into ~/.cache/ridematch"
ls "$tmp/home/.cache/ridematch/roads-"*.dist > /dev/null || fail "no road distance table was cached"
# --data still wins, and a bad one is a clear error.
if run simulate --data "$tmp/nowhere" --policy fixed:10 --episodes 1 2> "$tmp/err"; then fail "--data to a missing directory succeeded"; fi
grep -q "does not exist" "$tmp/err" || fail "unclear error for a missing --data: $(cat "$tmp/err")"
echo "install_check: the installed lean binary works from $tmp/elsewhere on its embedded data"
