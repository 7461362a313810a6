// The wasm benchmark (bench/wasm.mjs, the `bench` binding) runs the shipped
// student in headless Chromium and reports consistent figures. Times are not
// asserted (speed is measured by scripts/bench.sh, not tested); one timed run
// after no warm-up keeps this short. Run: node --test tests/e2e/
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { execFile } from 'node:child_process';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { promisify } from 'node:util';

const ROOT = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '../..');
const run = (...args) => promisify(execFile)(process.execPath, ['bench/wasm.mjs', ...args], { cwd: ROOT });

test('bench/wasm.mjs times the shipped student in the browser', async () => {
  const { stdout } = await run('--warmup', '0', '--runs', '1', '--steps', '2');
  const r = JSON.parse(stdout.trim().split('\n').at(-1));
  assert.equal(r.where, 'wasm');
  assert.equal(r.example, 'push');
  assert.equal(r.stage1_file, 'assets/student/stage1.safetensors');
  assert.equal(r.tokenizer_file, 'assets/tokenizer.json');
  assert.equal(r.runs, 1);
  assert.equal(r.steps, 2);
  for (const k of ['load', 'input', 'stage1', 'step', 'decode', 'per_frame', 'per_frame_streamed', 'total']) {
    assert.ok(Number.isFinite(r[k]) && r[k] > 0, `${k} = ${r[k]}`);
  }
  const close = (a, b) => Math.abs(a - b) < 1e-6 * Math.max(1, b);
  assert.ok(close(r.per_frame, r.stage1 + 2 * r.step + r.decode), 'per frame = Stage I + 2 steps + one decode');
  assert.ok(close(r.per_frame_streamed, r.stage1 + 2 * (r.step + r.decode)), 'streamed = Stage I + 2 (step + decode)');
  assert.ok(r.total > r.per_frame, 'a whole prediction (two frames and the input) takes longer than one frame');
});

test('bench/wasm.mjs --pkg times each build in turn (simd128, relaxed-simd), each line naming its build', async () => {
  const { stdout } = await run('--warmup', '0', '--runs', '1', '--steps', '1', '--pkg', 'pkg,pkg-relaxed');
  const rows = stdout.trim().split('\n').map((l) => JSON.parse(l));
  assert.deepEqual(rows.map((r) => [r.pkg, r.round]), [['pkg', 0], ['pkg-relaxed', 0]]);
  await assert.rejects(run('--runs', '1', '--pkg', 'no-such-pkg'), (e) => /no no-such-pkg\/egopm\.js/.test(String(e.stderr)));
});

test('bench/wasm.mjs --tokenizer names the tokenizer the model goes with; another model\'s tokenizer is refused', async () => {
  // the tiny fixtures' Stage I goes with the shipped tokenizer; a file that is not a tokenizer is refused by the load
  const { stdout } = await run('crate/tests/fixtures/stage1_tiny_cosmo.safetensors', 'crate/tests/fixtures/stage2_tiny_flow.safetensors',
    '--tokenizer', 'assets/tokenizer.json', '--warmup', '0', '--runs', '1');
  const r = JSON.parse(stdout.trim().split('\n').at(-1));
  assert.equal(r.tokenizer_file, 'assets/tokenizer.json');
  assert.equal(r.stage2_file, 'crate/tests/fixtures/stage2_tiny_flow.safetensors');
  await assert.rejects(run('--tokenizer', 'assets/model.json', '--runs', '1'), (e) => /tokenizer/i.test(String(e.stderr)));
  await assert.rejects(run('--tokenizer', '/etc/hostname', '--runs', '1'), (e) => /inside the repository/.test(String(e.stderr)));
});

test('bench/wasm.mjs refuses an example that does not exist', async () => {
  await assert.rejects(run('--example', 'no-such-example', '--runs', '1'), (e) => {
    assert.match(String(e.stderr), /no example no-such-example/);
    return true;
  });
});
