#!/usr/bin/env bash
# Benchmarks side by side with SciPy / networkx on the same instances (see `ridematch bench --help`).
source "$(dirname "$0")/setup.sh"
ensure_apt build-essential pkg-config python3-venv
ensure_venv "$RIDEMATCH_ROOT/tests/python/requirements-bench.txt"
build_release
"$RIDEMATCH_BIN" bench --reference "$VENV/bin/python" "$@"
