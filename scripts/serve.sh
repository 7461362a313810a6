#!/usr/bin/env bash
# Sets up, builds the wasm packages (pkg/ and pkg-relaxed/ for the worker, pkg-viewer/ for the viewer) and serves the demo page on
# 127.0.0.1 with a plain static server (no backend): open the URL it prints.
#   bash scripts/serve.sh [PORT]      (default 8000)
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
build_wasm
PORT=${1:-8000}
echo
echo "Ego-PM demo: http://127.0.0.1:$PORT/index.html"
echo "embed example: http://127.0.0.1:$PORT/web/embed.html   (Ctrl-C stops the server)"
exec python3 -m http.server --bind 127.0.0.1 "$PORT"
