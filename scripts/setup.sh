#!/usr/bin/env bash
# Sets up what egopm's tools and tests need, reusing whatever is already there.
# The other scripts source it (it sets `set -euo pipefail`); it exports:
#   EGOPM_CACHE       persistent cache outside the clone (default ~/.cache/egopm)
#   CARGO_TARGET_DIR  persistent cargo target dir (default $EGOPM_CACHE/target)
#   EGOPM_PY          the Python of the data-tooling venv ($EGOPM_CACHE/venv)
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
export EGOPM_CACHE=${EGOPM_CACHE:-$HOME/.cache/egopm}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$EGOPM_CACHE/target}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$EGOPM_CACHE"
# Mesa's drivers want a private runtime dir (else they warn on every start)
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "$XDG_RUNTIME_DIR" ]; then
  export XDG_RUNTIME_DIR=$EGOPM_CACHE/xdg-runtime
  mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
fi

say() { printf '[setup] %s\n' "$*" >&2; }

# Debian packages: the libraries MuJoCo needs to render headless (EGL /
# OSMesa), Vulkan's loader and Mesa's CPU driver (lavapipe) for the viewer's
# native wgpu test, and python3-venv where Debian's python3 lacks venv.
APT_PKGS=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libvulkan1 mesa-vulkan-drivers)
missing=()
for p in "${APT_PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
python3 -m venv --help >/dev/null 2>&1 || missing+=(python3-venv)
if [ ${#missing[@]} -gt 0 ]; then
  say "installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -q >/dev/null
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q "${missing[@]}" >/dev/null
fi

# Rust: the machine's rustup toolchain, plus the wasm32 target (the crate must
# keep building for the browser).
if ! command -v cargo >/dev/null 2>&1 || ! command -v rustup >/dev/null 2>&1; then
  say "cargo and rustup not found: install a rustup Rust toolchain (1.85 or newer) first"; exit 1
fi
if ! rustup target list --installed | grep -qx wasm32-unknown-unknown; then
  say "adding the Rust target wasm32-unknown-unknown"
  rustup target add wasm32-unknown-unknown >/dev/null || { say "rustup could not add wasm32-unknown-unknown"; exit 1; }
fi

# One Python venv for tools/metaworld, tools/egohand, tools/peers, tools/photos and train/, updated only when
# their requirements change.
VENV=$EGOPM_CACHE/venv
REQS=("$ROOT/tools/metaworld/requirements.txt" "$ROOT/tools/egohand/requirements.txt" "$ROOT/train/requirements.txt"
      "$ROOT/crate/python/requirements.txt" "$ROOT/tools/peers/requirements.txt" "$ROOT/tools/photos/requirements.txt")
want=$(cat "${REQS[@]}" | sha256sum | cut -d' ' -f1)
if [ ! -x "$VENV/bin/python" ] || [ "$(cat "$VENV/.requirements.sha256" 2>/dev/null)" != "$want" ]; then
  say "setting up the Python venv in $VENV (${REQS[*]#$ROOT/})"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --disable-pip-version-check "${REQS[@]/#/-r}"
  echo "$want" > "$VENV/.requirements.sha256"
fi
export EGOPM_PY=$VENV/bin/python

# The Python bindings (`import egopm`, crate/python): the release CLI beside
# them (their tests compare the two) and the wheel, built with maturin and
# installed into the venv. Exports EGOPM_BIN.
build_python() {
  say "building the egopm CLI and the Python wheel (crate/python, maturin) into $EGOPM_CACHE/wheels"
  (cd "$ROOT" && cargo build --release --locked --bin egopm)
  export EGOPM_BIN=$CARGO_TARGET_DIR/release/egopm
  rm -rf "$EGOPM_CACHE/wheels"
  (cd "$ROOT" && "$VENV/bin/maturin" build --quiet --release --locked -m crate/python/Cargo.toml \
     --compatibility linux -o "$EGOPM_CACHE/wheels")
  "$VENV/bin/pip" install -q --disable-pip-version-check --force-reinstall --no-deps "$EGOPM_CACHE"/wheels/egopm-*.whl
}

# The browser side, on demand: `setup_web` for building the wasm package
# (wasm-pack and the wasm-bindgen CLI of the version Cargo.lock pins; both
# from crates.io, since neither may be downloaded prebuilt here),
# `setup_browser_tests` for the tests (Debian chromium + chromium-driver,
# node/npm and tests/e2e's npm packages).
apt_install() {
  local missing=()
  for p in "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    say "installing Debian packages: ${missing[*]}"
    local SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q "${missing[@]}" >/dev/null
  fi
}

setup_web() {
  export PATH="$HOME/.cargo/bin:$PATH"
  local want
  want=$(awk '/^name = "wasm-bindgen"$/ {getline; gsub(/"/, "", $3); print $3; exit}' "$ROOT/Cargo.lock")
  if [ "$(wasm-bindgen --version 2>/dev/null | awk '{print $2}')" != "$want" ]; then
    say "installing wasm-bindgen-cli $want (matches Cargo.lock; ~7 min the first time)"
    cargo install -q wasm-bindgen-cli --version "$want"
  fi
  if ! command -v wasm-pack >/dev/null 2>&1; then
    say "installing wasm-pack (~3 min the first time)"
    cargo install -q wasm-pack --version 0.15.1
  fi
}

# Builds the wasm packages: pkg/ (the worker's: the models and the
# pipeline, feature `model`), pkg-relaxed/ (the same with relaxed-simd, which
# the worker picks where the browser has it) and pkg-viewer/ (the page's
# viewer alone, no model). None has the `native` feature, so none holds the dataset
# reader and the evaluations (checked: the dataset's format name must not
# appear in them).
build_wasm() {
  setup_web
  say "building the wasm packages into pkg/ and pkg-relaxed/ (the worker's: simd128, and relaxed-simd) and pkg-viewer/ (the viewer's)"
  (cd "$ROOT" && wasm-pack --quiet build --release --target web --no-pack crate --out-dir ../pkg -- --no-default-features --features model)
  (cd "$ROOT" && wasm-pack --quiet build --release --target web --no-pack crate --out-dir ../pkg-viewer -- --no-default-features --features viewer)
  # the model again with relaxed-simd (fused multiply-add; Chromium has it): the page picks it where the browser validates it
  # (its own target directory: other RUSTFLAGS would otherwise rebuild everything each time)
  (cd "$ROOT" && CARGO_TARGET_DIR="$CARGO_TARGET_DIR/relaxed-simd" RUSTFLAGS="-C target-feature=+simd128,+relaxed-simd" \
     wasm-pack --quiet build --release --target web \
     --no-pack crate --out-dir ../pkg-relaxed -- --no-default-features --features model)
  # the functions' symbol names out (stack traces only; 1.1 MB of the worker's module)
  python3 "$ROOT/scripts/strip-wasm-names.py" "$ROOT"/pkg/egopm_bg.wasm "$ROOT"/pkg-relaxed/egopm_bg.wasm "$ROOT"/pkg-viewer/egopm_bg.wasm
  # and each gzip-compressed beside itself, which the page fetches and inflates (web/cached.js)
  gzip -9 -n -k -f "$ROOT"/pkg/egopm_bg.wasm "$ROOT"/pkg-relaxed/egopm_bg.wasm "$ROOT"/pkg-viewer/egopm_bg.wasm
  local m
  for m in pkg/egopm_bg.wasm pkg-relaxed/egopm_bg.wasm pkg-viewer/egopm_bg.wasm; do
    if grep -q "egopm-episodes" "$ROOT/$m"; then
      say "$m holds the dataset reader: the native feature leaked into the wasm build"; exit 1
    fi
  done
}

# The peer benchmark's browser half (bench/peers.mjs): onnxruntime-web from npm.
setup_peers_web() {
  local lock="$ROOT/bench/peers/package-lock.json" stamp="$ROOT/bench/peers/node_modules/.lock.sha256"
  if [ ! -d "$ROOT/bench/peers/node_modules" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$(sha256sum "$lock" | cut -d' ' -f1)" ]; then
    say "installing onnxruntime-web (bench/peers/package-lock.json)"
    (cd "$ROOT/bench/peers" && npm ci --no-audit --no-fund --loglevel=error >/dev/null)
    sha256sum "$lock" | cut -d' ' -f1 > "$stamp"
  fi
}

setup_browser_tests() {
  setup_web
  apt_install chromium chromium-driver
  # node and npm: any install will do (Debian's packages where there is none)
  if ! command -v node >/dev/null 2>&1 || ! command -v npm >/dev/null 2>&1; then
    apt_install nodejs npm
  fi
  local lock="$ROOT/tests/e2e/package-lock.json" stamp="$ROOT/tests/e2e/node_modules/.lock.sha256"
  if [ ! -d "$ROOT/tests/e2e/node_modules" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$(sha256sum "$lock" | cut -d' ' -f1)" ]; then
    say "installing the end-to-end test's npm packages (tests/e2e/package-lock.json)"
    (cd "$ROOT/tests/e2e" && npm ci --no-audit --no-fund --loglevel=error >/dev/null)
    sha256sum "$lock" | cut -d' ' -f1 > "$stamp"
  fi
}
