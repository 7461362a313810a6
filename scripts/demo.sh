#!/usr/bin/env bash
# Sets up, builds the egopm CLI and runs it on the committed episodes
# (assets/episodes): dataset statistics and two contact sheets in out/.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
cargo build --release --locked --bin egopm
EGOPM=$CARGO_TARGET_DIR/release/egopm
mkdir -p out
"$EGOPM" data stats --data assets/episodes
"$EGOPM" data sheet --data assets/episodes --episode test/pick-place/200000 --out out/episode-sheet.png
"$EGOPM" data sheet --data assets/episodes --windows 8 --seed 0 --out out/window-sheet.png
echo "open out/episode-sheet.png and out/window-sheet.png to check the labels by eye"
