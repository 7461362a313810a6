#!/usr/bin/env bash
# Per-stage timings of a model, natively (1 and 2 threads) and in headless
# Chromium's wasm (one thread), on the push example, from one command:
#   scripts/bench.sh [STAGE1 STAGE2] [--steps N] [--warmup N] [--runs N]
# (default: the shipped files named by assets/model.json). Prints one JSON
# line per setting (medians; see `egopm bench --help`) and a table. Run it on
# an idle machine: the figures are wall-clock times.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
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
node bench/wasm.mjs "${files[0]}" "${files[1]}" "$@" | tee -a "$out"
"$EGOPM_PY" - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
print(f"\n{'where':<16}{'steps':>6}{'Stage I':>9}{'step':>8}{'decode':>8}{'per frame':>11}{'streamed':>10}{'total':>9}  (ms, medians)")
for r in rows:
    where = r.get("where", "native") + f" {r['threads']}t"
    print(f"{where:<16}{r['steps']:>6}{r['stage1']:>9.1f}{r['step']:>8.1f}{r['decode']:>8.1f}{r['per_frame']:>11.1f}"
          f"{r['per_frame_streamed']:>10.1f}{r['total']:>9.1f}")
PY
rm -f "$out"
