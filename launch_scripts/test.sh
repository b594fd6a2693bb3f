#!/usr/bin/env bash
# The whole test suite, from a fresh machine: installs what the tests need (Debian packages, with
# Chromium for the live page's screenshot test; the torch venv for the trainer's tests; the
# Python peers; rclpy with msg/ built by rosidl; the Python package, `pip install ./python`, in a
# fresh venv), then `cargo test` with every feature, formatting and lints, and the lean install
# (no torch) checked from another directory.
# Arguments go to `cargo test` (e.g. `--test ros_faults`) and skip the format, lint and install checks.
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config python3-venv util-linux iproute2 chromium
build_release full
ensure_venv "$RIDEMATCH_ROOT/tests/python/requirements-ros.txt"
ensure_ros_peer
ensure_python_package
cd "$RIDEMATCH_ROOT"
cargo test --release --locked --features "$FULL_FEATURES" "$@"
if [ $# -eq 0 ]; then
  log "cargo fmt --check"
  cargo fmt --check
  log "cargo clippy --all-targets (features $FULL_FEATURES, warnings are errors)"
  cargo clippy --release --locked -q --all-targets --features "$FULL_FEATURES" -- -D warnings
  log "the offline core without ROS or torch"
  cargo clippy --release --locked -q --lib --no-default-features -- -D warnings
  log "the Python package's Rust extension (python/)"
  (cd python && cargo fmt --check && CARGO_TARGET_DIR="$RIDEMATCH_ROOT/python/target" \
    cargo clippy --release --locked -q -- -D warnings)
  bash tests/install_check.sh
fi
