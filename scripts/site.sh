#!/usr/bin/env bash
# Writes the demo as a self-contained static site, for a project page:
#   bash scripts/site.sh OUT [--no-build] [--package]
# --no-build copies the wasm packages already built (else they are built
# first, as serve.sh does); --package also makes OUT an npm package of the
# widget (package.json with `exports`, TypeScript declarations written from
# the widget's JSDoc into web/*.d.ts): `npm pack OUT`, then install the
# tarball and load node_modules/egopm-widget/web/ego-pm.js.
# OUT holds the demo page (index.html), the embedding guide (web/embed.html),
# the widget, its worker and viewer (web/), the wasm packages (pkg/,
# pkg-relaxed/, pkg-viewer/: the JS glue and the module, plain and gzip-compressed, no TypeScript or
# package files), the shipped model (assets/model.json and the files it
# lists) and the gallery (assets/examples/). Every URL inside is relative,
# so the folder works from any sub-path of a static host (say
# https://lab.example/ego-pm/) with no special headers and no rewrites;
# tests/e2e checks it served under /lab/ego-pm/ and embedded from another
# folder of the same host.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-}
[ -n "$out" ] && [ "${out#--}" = "$out" ] || { echo "usage: bash scripts/site.sh OUT [--no-build] [--package]" >&2; exit 2; }
shift
build=1 package=0
for a in "$@"; do
  case "$a" in
    --no-build) build=0 ;;
    --package) package=1 ;;
    *) echo "site.sh: unknown option $a (--no-build, --package)" >&2; exit 2 ;;
  esac
done
if [ $build = 1 ]; then
  . scripts/setup.sh
  build_wasm
fi
tsc=tests/e2e/node_modules/.bin/tsc
if [ $package = 1 ] && [ ! -x "$tsc" ]; then
  (. scripts/setup.sh && setup_browser_tests) # the e2e npm packages hold TypeScript
fi
for p in pkg pkg-relaxed pkg-viewer; do
  [ -f "$p/egopm_bg.wasm" ] && [ -f "$p/egopm_bg.wasm.gz" ] || { echo "$p/egopm_bg.wasm(.gz) is missing: run without --no-build" >&2; exit 1; }
  # the compressed copy is what browsers fetch: it must be this module (a wasm-pack build by hand leaves an old one)
  gzip -dc "$p/egopm_bg.wasm.gz" | cmp -s - "$p/egopm_bg.wasm" || { echo "$p/egopm_bg.wasm.gz is not $p/egopm_bg.wasm compressed: run without --no-build" >&2; exit 1; }
done
mkdir -p "$out"
out=$(cd "$out" && pwd)
rm -rf "$out/web" "$out/pkg" "$out/pkg-relaxed" "$out/pkg-viewer" "$out/assets" "$out/index.html"
mkdir -p "$out/web" "$out/assets/examples"
cp index.html "$out/"
cp web/*.js web/*.css web/*.html "$out/web/"
for p in pkg pkg-relaxed pkg-viewer; do
  mkdir -p "$out/$p"
  cp "$p/egopm.js" "$p/egopm_bg.wasm" "$p/egopm_bg.wasm.gz" "$out/$p/"
done
# the model: its manifest and exactly the files it lists
cp assets/model.json assets/tokenizer.json "$out/assets/"
python3 - "$out" <<'PY'
import json, os, shutil, sys
out = sys.argv[1]
m = json.load(open("assets/model.json"))
for f in m["files"].values():
    dst = os.path.join(out, "assets", f["path"])
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    shutil.copyfile(os.path.join("assets", f["path"]), dst)
PY
cp assets/examples/examples.json assets/examples/*.png "$out/assets/examples/"
if [ $package = 1 ]; then
  # the widget's types from its JSDoc (declarations only: the JS ships as it is)
  "$tsc" --allowJs --declaration --emitDeclarationOnly --noCheck --target es2022 --module es2022 --moduleResolution bundler \
    --lib es2022,dom,dom.iterable --skipLibCheck --outDir "$out/web" web/ego-pm.js
  version=$(awk -F'"' '/^version = / {print $2; exit}' crate/Cargo.toml)
  cat > "$out/package.json" <<JSON
{
  "name": "egopm-widget",
  "version": "$version",
  "description": "The <ego-pm> widget: the Ego-centric Predictive Model in the browser (WebAssembly, a Web Worker), with its shipped model",
  "type": "module",
  "license": "MIT OR Apache-2.0",
  "exports": {
    ".": { "types": "./web/ego-pm.d.ts", "default": "./web/ego-pm.js" },
    "./web/*": "./web/*",
    "./assets/*": "./assets/*"
  },
  "types": "./web/ego-pm.d.ts",
  "files": ["index.html", "web/", "pkg/", "pkg-relaxed/", "pkg-viewer/", "assets/"],
  "sideEffects": ["./web/ego-pm.js"]
}
JSON
fi
du -sb "$out" | awk '{printf "wrote %s: %.1f MB\n", $2, $1 / 1e6}'
