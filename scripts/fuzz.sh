#!/usr/bin/env bash
# Coverage-guided fuzzing (libFuzzer through cargo-fuzz, nightly toolchain)
# of every parser of untrusted bytes: frames, weights, manifest, tokenizer,
# protocol (crate/fuzz/fuzz_targets). Each target runs SECONDS (default 600)
# from the committed seeds (crate/fuzz/seeds/TARGET; the weights target
# starts from the tiny model fixtures of crate/tests/fixtures, f32 and Q8_0) plus what earlier
# runs found ($EGOPM_CACHE/fuzz/TARGET). A crash stops with the input in
# crate/fuzz/artifacts/TARGET/; add it to crate/tests/fuzz_regressions.rs.
#
#   bash scripts/fuzz.sh [SECONDS] [TARGET...]     # e.g. bash scripts/fuzz.sh 20 (the CI smoke)
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/setup.sh
secs=${1:-600}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(frames weights manifest tokenizer protocol)

if ! rustup toolchain list | grep -q '^nightly'; then
  say "installing the nightly toolchain (libFuzzer needs -Z sanitizer options)"
  if ! rustup toolchain install nightly --profile minimal >/dev/null; then
    # the stable replay of the seeds and regressions (crate/tests/fuzz_regressions.rs) still runs in cargo test
    say "no nightly toolchain could be installed: libFuzzer cannot run here"
    [ "${EGOPM_FUZZ_OPTIONAL:-0}" = 1 ] && exit 0 || exit 1
  fi
fi
if ! cargo fuzz --version >/dev/null 2>&1; then
  say "installing cargo-fuzz 0.13.2 (~2 min the first time)"
  cargo install -q cargo-fuzz --version 0.13.2 --locked
fi
cargo build -q --release --locked --bin egopm   # quantizes a seed of the weights target
egopm=$CARGO_TARGET_DIR/release/egopm
export CARGO_TARGET_DIR=$EGOPM_CACHE/target-fuzz
say "building the fuzz targets (nightly, coverage instrumented)"
cargo +nightly fuzz build -O --fuzz-dir crate/fuzz >&2

for t in "${targets[@]}"; do
  work=$EGOPM_CACHE/fuzz/$t
  mkdir -p "$work"
  if [ "$t" = weights ] && [ ! -e "$work/.seeded" ]; then
    cp crate/tests/fixtures/{stage1_tiny_cosmo,stage2_tiny_composite,blind_tiny}.safetensors "$work/"
    "$egopm" quantize --weights crate/tests/fixtures/stage1_tiny_cosmo.safetensors \
      --out "$work/stage1_tiny_q8.safetensors" >/dev/null
    touch "$work/.seeded"
  fi
  say "fuzzing $t for $secs s"
  log=$work/last-run.log
  seeds=(); [ -d "crate/fuzz/seeds/$t" ] && seeds=("crate/fuzz/seeds/$t")
  if ! cargo +nightly fuzz run -O --fuzz-dir crate/fuzz "$t" "$work" "${seeds[@]}" -- \
      -max_total_time="$secs" -rss_limit_mb=3072 -timeout=30 -max_len=1048576 -print_final_stats=1 >"$log" 2>&1; then
    tail -40 "$log" >&2
    say "$t: a crash (the input is in crate/fuzz/artifacts/$t/)"; exit 1
  fi
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo "?")
  cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*' || echo "?")
  echo "$t: $execs executions in $secs s, coverage $cov edges, corpus $(ls "$work" | wc -l) inputs, no crash"
done
