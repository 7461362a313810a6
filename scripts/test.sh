#!/usr/bin/env bash
# Sets up everything and runs every test: the Rust crate (unit, integration,
# CLI, the worker session, and every model module against its PyTorch
# mirror's fixtures), the wasm build and its tests in headless Chromium, the
# end-to-end browser tests of the demo page and the embed snippet, the
# training-side Python (train/: modules, fixtures current, smoke trainings),
# the Python bindings against the CLI (crate/python), the data tools
# (tools/metaworld, tools/egohand), the closed-loop harness's smoke
# (tools/closedloop) and the peer benchmark's native half (tools/peers).
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh

echo "== cargo test (target dir: $CARGO_TARGET_DIR)"
cargo test --workspace --locked

echo "== wasm-pack test --headless --chrome (the shipped model in the browser vs native)"
setup_browser_tests
(cd crate && wasm-pack test --headless --chrome --release . --locked --no-default-features --features model --test wasm)
echo "== the same with relaxed-simd (the page's build in Chromium: its fused multiply-add tiles)"
(cd crate && CARGO_TARGET_DIR="$CARGO_TARGET_DIR/relaxed-simd" RUSTFLAGS="-C target-feature=+simd128,+relaxed-simd" \
   wasm-pack test --headless --chrome --release . --locked --no-default-features --features model --test wasm)

echo "== build pkg/ and run the end-to-end browser tests (node --test tests/e2e/)"
build_wasm
EGOPM_ARTIFACTS=${EGOPM_ARTIFACTS:-$ROOT/out/e2e} node --test --test-reporter=spec tests/e2e/
echo "screenshots: ${EGOPM_ARTIFACTS:-$ROOT/out/e2e}"

echo "== pytest train (the PyTorch mirrors, fixtures, smoke trainings)"
"$EGOPM_PY" -m pytest -q -p no:cacheprovider train/tests

echo "== fuzz smoke: each fuzz target 15 s under libFuzzer (bash scripts/fuzz.sh 15; 600 s each is the full run)"
EGOPM_FUZZ_OPTIONAL=1 bash scripts/fuzz.sh 15

echo "== the Python bindings: build the wheel, pytest crate/python/tests (the same numbers as egopm predict)"
build_python
"$EGOPM_PY" -m pytest -q -p no:cacheprovider crate/python/tests

echo "== pytest tools/peers (the peer benchmark's export and its native half agree with PyTorch)"
"$EGOPM_PY" -m pytest -q -p no:cacheprovider tools/peers/tests

echo "== pytest tools/metaworld (projection vs segmentation, determinism, generator)"
export LP_NUM_THREADS=1
"$EGOPM_PY" -m pytest -q -p no:cacheprovider tools/metaworld/tests

echo "== pytest tools/egohand (hand boxes vs segmentation, task success, determinism, the shard format)"
EGOHAND_TEST_WORKERS=1 "$EGOPM_PY" -m pytest -q -p no:cacheprovider tools/egohand/tests

echo "== pytest tools/closedloop (the controller, the loop against the dataset, a two-episode smoke)"
"$EGOPM_PY" -m pytest -q -p no:cacheprovider tools/closedloop/tests
