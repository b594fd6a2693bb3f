#!/usr/bin/env bash
# The whole test suite, from a fresh machine: installs what the tests need, then `cargo test`.
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config python3-venv util-linux iproute2
build_release
ensure_venv "$RIDEMATCH_ROOT/tests/python/requirements-ros.txt"
cd "$RIDEMATCH_ROOT"
cargo test --release --locked --features "$CARGO_FEATURES" "$@"
