# Shared set-up for the launch scripts; source it, don't run it. Idempotent: a second run only
# checks what is there. Installs nothing outside the checkout except Debian packages (as root).
set -euo pipefail

RIDEMATCH_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export RIDEMATCH_ROOT
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$RIDEMATCH_ROOT/target}"
VENV="$RIDEMATCH_ROOT/.venv"

log() { printf '\033[1m[ridematch]\033[0m %s\n' "$*" >&2; }

# Debian packages the build needs (a C compiler for -sys crates, pkg-config).
ensure_apt() {
  local missing=()
  for pkg in "$@"; do dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg"); done
  if [ ${#missing[@]} -gt 0 ]; then
    log "installing Debian packages: ${missing[*]}"
    if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; else SUDO=; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
  fi
}

# The project virtualenv with the pinned Python packages of a requirements file.
ensure_venv() {
  local requirements="$1"
  if [ ! -x "$VENV/bin/python" ]; then
    log "creating $VENV"
    python3 -m venv "$VENV"
  fi
  local stamp="$VENV/.installed-$(basename "$requirements")"
  if [ ! -f "$stamp" ] || ! cmp -s "$requirements" "$stamp"; then
    log "installing Python packages from $requirements"
    "$VENV/bin/pip" install -q --disable-pip-version-check -r "$requirements"
    cp "$requirements" "$stamp"
  fi
}

# libtorch for the `rl` feature comes from PyTorch 2.15.0 in the venv (tch 0.27 pairs with it).
ensure_torch() {
  ensure_venv "$RIDEMATCH_ROOT/tests/python/requirements-torch.txt"
  export LIBTORCH_USE_PYTORCH=1
  export PATH="$VENV/bin:$PATH"
}

# The genuine ROS 2 peer of the tests: rclpy (rmw_fastrtps_cpp) in its own venv, and msg/ built by
# the real rosidl generators into build/msg-install (rebuilt when msg/ changes).
ROS_VENV="$RIDEMATCH_ROOT/.venv-ros"
MSG_INSTALL="$RIDEMATCH_ROOT/build/msg-install"
ensure_ros_peer() {
  local requirements="$RIDEMATCH_ROOT/tests/python/requirements-rclpy.txt"
  if [ ! -x "$ROS_VENV/bin/python" ]; then
    log "creating $ROS_VENV"
    python3 -m venv "$ROS_VENV"
  fi
  local stamp="$ROS_VENV/.installed-requirements-rclpy.txt"
  if [ ! -f "$stamp" ] || ! cmp -s "$requirements" "$stamp"; then
    log "installing rclpy and the rosidl generators from $requirements"
    "$ROS_VENV/bin/pip" install -q --disable-pip-version-check -r "$requirements"
    # The wheels' exported CMake files name the wheel builder's Python paths: point them here.
    local inc np
    inc=$("$ROS_VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
    np=$("$ROS_VENV/bin/python" -c 'import numpy; print(numpy.get_include())')
    grep -rl /opt/python/cp311-cp311 "$ROS_VENV/share" 2>/dev/null | xargs -r sed -i \
      -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$np#g" \
      -e "s#/opt/python/cp311-cp311/include/python3.11#$inc#g"
    cp "$requirements" "$stamp"
    rm -rf "$MSG_INSTALL"
  fi
  local msg_sum
  msg_sum=$(cd "$RIDEMATCH_ROOT" && find msg -type f | sort | xargs sha256sum | sha256sum | cut -d' ' -f1)
  if [ ! -f "$MSG_INSTALL/.msg-sha256" ] || [ "$(cat "$MSG_INSTALL/.msg-sha256")" != "$msg_sum" ]; then
    log "building msg/ with the rosidl generators into $MSG_INSTALL"
    rm -rf "$RIDEMATCH_ROOT/build/msg" "$MSG_INSTALL"
    mkdir -p "$RIDEMATCH_ROOT/build"
    (
      export PATH="$ROS_VENV/bin:$PATH" AMENT_PREFIX_PATH="$ROS_VENV" CMAKE_PREFIX_PATH="$ROS_VENV"
      cmake -S "$RIDEMATCH_ROOT/msg" -B "$RIDEMATCH_ROOT/build/msg" -DCMAKE_INSTALL_PREFIX="$MSG_INSTALL" \
        -DPython3_EXECUTABLE="$ROS_VENV/bin/python" -DBUILD_TESTING=OFF > "$RIDEMATCH_ROOT/build/msg.log" 2>&1 &&
      cmake --build "$RIDEMATCH_ROOT/build/msg" -j2 >> "$RIDEMATCH_ROOT/build/msg.log" 2>&1 &&
      cmake --install "$RIDEMATCH_ROOT/build/msg" >> "$RIDEMATCH_ROOT/build/msg.log" 2>&1
    ) || { tail -n 30 "$RIDEMATCH_ROOT/build/msg.log" >&2; log "building msg/ failed (log: build/msg.log)"; return 1; }
    echo "$msg_sum" > "$MSG_INSTALL/.msg-sha256"
  fi
}

# The Python package (python/, maturin + PyO3) as a user installs it: `pip install ./python` into
# a fresh virtualenv build/py-venv (made new when python/ or the core's sources change), with
# pytest for its tests; and into the torch venv .venv beside Stable-Baselines3 (ensure_torch first),
# for the SB3 tests. Its Rust extension builds into python/target (once: the second install reuses it).
PY_VENV="$RIDEMATCH_ROOT/build/py-venv"
ensure_python_package() {
  local sum
  sum=$(cd "$RIDEMATCH_ROOT" && find python src msg build.rs Cargo.toml Cargo.lock data -type f \
    -not -path 'python/target/*' -not -name '*.pyc' | sort | xargs sha256sum | sha256sum | cut -d' ' -f1)
  if [ ! -x "$PY_VENV/bin/python" ] || [ "$(cat "$PY_VENV/.source-sha256" 2>/dev/null)" != "$sum" ]; then
    log "installing the Python package into a fresh $PY_VENV (pip install ./python)"
    rm -rf "$PY_VENV"
    python3 -m venv "$PY_VENV"
    (cd "$RIDEMATCH_ROOT" && CARGO_TARGET_DIR="$RIDEMATCH_ROOT/python/target" \
      "$PY_VENV/bin/pip" install -q --disable-pip-version-check ./python pytest==9.2.0)
    echo "$sum" > "$PY_VENV/.source-sha256"
  fi
  if [ "$(cat "$VENV/.ridematch-source-sha256" 2>/dev/null)" != "$sum" ]; then
    log "installing the Python package into $VENV (beside PyTorch and Stable-Baselines3)"
    (cd "$RIDEMATCH_ROOT" && CARGO_TARGET_DIR="$RIDEMATCH_ROOT/python/target" \
      "$VENV/bin/pip" install -q --disable-pip-version-check --force-reinstall --no-deps ./python)
    echo "$sum" > "$VENV/.ridematch-source-sha256"
  fi
}

# Two feature sets share one target dir (dependencies are built once for both):
#   lean  `ros,security,live`     the nodes (DDS Security available with --keystore, the
#                                 recorder's live view with --live), simulation, evaluation,
#                                 learned policies (inference is pure Rust); what the main job and
#                                 most scripts need, no torch anywhere.
#   full  `rl,ros,security,live`  adds the PPO trainer on libtorch (PyTorch 2.15.0 from the venv).
# Switching between them relinks only ridematch itself.
LEAN_FEATURES="ros,security,live"
FULL_FEATURES="rl,ros,security,live"

# build_release [lean|full]
build_release() {
  local features="$LEAN_FEATURES"
  # DDS Security links OpenSSL; keystore.sh runs the openssl command.
  ensure_apt build-essential pkg-config libssl-dev openssl
  if [ "${1:-lean}" = full ]; then
    ensure_torch
    features="$FULL_FEATURES"
  fi
  log "building ridematch (release, features: $features)"
  (cd "$RIDEMATCH_ROOT" && cargo build --release --locked -q --features "$features")
}

# Scripts run the checkout's data/ (what `results --ship` and `tune-rule` write), not the copy
# built into the binary.
export RIDEMATCH_DATA="${RIDEMATCH_DATA:-$RIDEMATCH_ROOT/data}"

RIDEMATCH_BIN="$CARGO_TARGET_DIR/release/ridematch"

# The command prefix that runs something in a new private network namespace (as root, or as a
# user through a user namespace): DDS traffic then stays on its loopback.
netns_prefix() {
  if [ "$(id -u)" -eq 0 ]; then NS=(unshare -n); else NS=(unshare -rn); fi
}

# in_private_netns "$0" "$@": re-runs the calling script once inside a private network namespace
# (the environment passes through), then brings its loopback up.
in_private_netns() {
  if [ "${IN_NS:-0}" != 1 ]; then
    netns_prefix
    IN_NS=1 exec "${NS[@]}" bash "$@"
  fi
  ip link set lo up
}
