#!/usr/bin/env bash
# Sets up everything and runs every test: the Rust crate (unit, integration,
# CLI, and every model module against its PyTorch mirror's fixtures), the
# wasm32 build, the training-side Python (train/: modules, fixtures current,
# smoke trainings) and the data tools (tools/metaworld).
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh

echo "== cargo test (target dir: $CARGO_TARGET_DIR)"
cargo test --workspace --locked

echo "== cargo check --target wasm32-unknown-unknown (the library builds for the browser)"
cargo check --lib --locked --target wasm32-unknown-unknown

echo "== pytest train (the PyTorch mirrors, fixtures, smoke trainings)"
"$EGOPM_PY" -m pytest -q -p no:cacheprovider train/tests

echo "== pytest tools/metaworld (projection vs segmentation, determinism, generator)"
export LP_NUM_THREADS=1
"$EGOPM_PY" -m pytest -q -p no:cacheprovider tools/metaworld/tests
