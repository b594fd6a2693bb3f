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

# Every script builds the same feature set into the same target dir: no rebuild ping-pong.
CARGO_FEATURES="rl,ros"

build_release() {
  ensure_torch
  log "building ridematch (release, features: $CARGO_FEATURES)"
  (cd "$RIDEMATCH_ROOT" && cargo build --release --locked -q --features "$CARGO_FEATURES")
}

RIDEMATCH_BIN="$CARGO_TARGET_DIR/release/ridematch"
