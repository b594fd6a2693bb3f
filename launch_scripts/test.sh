#!/usr/bin/env bash
# The whole test suite, from a fresh machine: installs what the tests need, then `cargo test`.
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config python3-venv
build_release
cd "$RIDEMATCH_ROOT"
cargo test --release --locked --features "$CARGO_FEATURES" "$@"
