#!/usr/bin/env bash
# Per-stage timings of a model, natively (1 and 2 threads) and in headless
# Chromium's wasm (one thread; both builds, simd128 and relaxed-simd), on the push example, from one command:
#   scripts/bench.sh [STAGE1 STAGE2] [--tokenizer F] [--steps N] [--warmup N] [--runs N]
# (default: the shipped files named by assets/model.json). Prints one JSON
# line per setting (medians; see `egopm bench --help`) and a table. Run it on
# an idle machine: the figures are wall-clock times.
#
#   scripts/bench.sh --peers [--rounds N] [--runs N]
# is the peer benchmark: the shipped student's Stage II UNet and decoder and Stage I's narration step
# exported to ONNX with the real inputs of one prediction (tools/peers), timed
# one thread in onnxruntime beside `egopm bench --modules`, and in headless
# Chromium in onnxruntime-web (wasm backend, SIMD) beside egopm's wasm (both of
# its builds: simd128 and relaxed-simd), interleaved rounds; every output is
# checked against PyTorch's. Prints a JSON line per side and a table of ratios.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
if [ "${1:-}" = "--peers" ]; then
  shift
  cargo build --release --locked --bin egopm >&2
  setup_browser_tests
  setup_peers_web
  build_wasm
  bin=$CARGO_TARGET_DIR/release/egopm dir=out/peers
  mkdir -p "$dir"
  s1=$("$EGOPM_PY" -c "import json; print(json.load(open('assets/model.json'))['files']['stage1']['path'])")
  s2=$("$EGOPM_PY" -c "import json; print(json.load(open('assets/model.json'))['files']['stage2']['path'])")
  "$bin" quantize --weights "assets/$s1" --dtype f32 --out "$dir/stage1-f32.safetensors" >&2
  "$bin" quantize --weights "assets/$s2" --dtype f32 --out "$dir/stage2-f32.safetensors" >&2
  "$EGOPM_PY" -m tools.peers.export --stage1 "$dir/stage1-f32.safetensors" --stage2 "$dir/stage2-f32.safetensors" --out "$dir" >&2
  out=$(mktemp)
  "$EGOPM_PY" -m tools.peers.native --dir "$dir" --egopm "$bin" --stage1 "assets/$s1" --stage2 "assets/$s2" "$@" | tee -a "$out"
  for p in pkg pkg-relaxed; do
    node bench/peers.mjs "$dir" "assets/$s1" "assets/$s2" --pkg "$p" "$@" | tee -a "$out"
  done
  "$EGOPM_PY" - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
mods = ["unet", "decoder", "narration"]
print(f"\n{'ms, one thread':<22}" + "".join(f"{m + ' egopm':>17}{'peer':>8}{'ratio':>7}" for m in mods))
for r in rows:
    peer = "onnxruntime" if r["where"] == "native" else "onnxruntime_web"
    where = r["where"] + ("" if r["where"] == "native" else f" ({r.get('pkg', 'pkg')})")
    e, o = r["ms"]["egopm"], r["ms"][peer]
    print(f"{where:<22}" + "".join(f"{e[m]:>17.3f}{o[m]:>8.3f}{r['ratio'][m]:>7.2f}" for m in mods)
          + ("" if r["outputs_agree"] else "  OUTPUTS DISAGREE"))
print("(ratio: the peer's time over egopm's, the median of the rounds' ratios)")
PY
  rm -f "$out"
  exit 0
fi
files=()
while [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; do files+=("$1"); shift; done
if [ ${#files[@]} -eq 0 ]; then
  files=($("$EGOPM_PY" -c "import json; f=json.load(open('assets/model.json'))['files']; print('assets/'+f['stage1']['path'], 'assets/'+f['stage2']['path'])"))
fi
[ ${#files[@]} -eq 2 ] || { echo "give STAGE1 and STAGE2 (or neither)" >&2; exit 2; }
cargo build --release --locked --bin egopm >&2
setup_browser_tests
build_wasm
out=$(mktemp)
for t in 1 2; do
  "$CARGO_TARGET_DIR/release/egopm" bench --stage1 "${files[0]}" --stage2 "${files[1]}" --threads $t --json "$@" | tee -a "$out"
done
# both wasm builds: pkg-relaxed/ is what Chromium's page runs, pkg/ what a browser without relaxed-simd runs
node bench/wasm.mjs "${files[0]}" "${files[1]}" --pkg pkg,pkg-relaxed "$@" | tee -a "$out"
"$EGOPM_PY" - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
print(f"\n{'where':<24}{'steps':>6}{'input':>7}{'Stage I':>9}{'step':>8}{'decode':>8}{'per frame':>11}{'streamed':>10}{'total':>9}"
      f"{'re-imagined':>13}  (ms, medians)")
for r in rows:
    where = r.get("where", "native") + (f" {r['pkg']}" if "pkg" in r else "") + f" {r['threads']}t"
    print(f"{where:<24}{r['steps']:>6}{r['input']:>7.1f}{r['stage1']:>9.1f}{r['step']:>8.1f}{r['decode']:>8.1f}{r['per_frame']:>11.1f}"
          f"{r['per_frame_streamed']:>10.1f}{r['total']:>9.1f}{r['reimagine']:>13.1f}")
PY
rm -f "$out"
