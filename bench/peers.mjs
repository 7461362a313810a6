// The peer benchmark's browser half (scripts/bench.sh --peers runs it after
// tools/peers): in one headless Chromium page, egopm's wasm (pkg/, one
// thread) and onnxruntime-web (its `wasm` backend, one thread, SIMD) time
// Stage II's UNet and decoder and Stage I's narration step on the same inputs, in interleaved rounds: each
// round egopm's `benchModules` (warm-ups, then the median of --runs), then
// each onnxruntime-web session the same way. The figure of each is the
// median of its rounds' medians, the ratio the median of the rounds' ratios; every output is checked against PyTorch's
// (max abs diff <= 1e-4). The page is cross-origin isolated, so
// performance.now() has microsecond resolution. Prints one JSON line.
//   node bench/peers.mjs DIR [STAGE1 STAGE2] [--rounds N] [--runs N] [--warmup N] [--pkg pkg]
// DIR (inside the repository): tools.peers.export's unet.onnx, decoder.onnx, narration.onnx, inputs.safetensors.
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from '../tests/e2e/node_modules/playwright-core/index.mjs';
import { serve } from '../tests/e2e/serve.mjs';

const ROOT = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '..');
const args = process.argv.slice(2);
const opt = (name, dflt) => {
  const i = args.indexOf(name);
  if (i < 0) return dflt;
  const v = args.splice(i, 2)[1];
  return v === undefined ? dflt : v;
};
const rounds = Number(opt('--rounds', 8));
const runs = Number(opt('--runs', 30));
const warmup = Number(opt('--warmup', 5));
const pkg = opt('--pkg', 'pkg');
const [dir, stage1 = 'assets/student/stage1.safetensors', stage2 = 'assets/student/stage2.safetensors'] = args;
if (!dir) throw new Error('usage: node bench/peers.mjs DIR [STAGE1 STAGE2] [--rounds N] [--runs N] [--warmup N] [--pkg pkg]');
const rel = (p) => {
  const r = path.relative(ROOT, path.resolve(p));
  if (r.startsWith('..')) throw new Error(`${p}: must lie inside the repository (it is served)`);
  return '/' + r.split(path.sep).join('/');
};
const ORT = '/bench/peers/node_modules/onnxruntime-web/dist/';
if (!fs.existsSync(path.join(ROOT, ORT, 'ort.wasm.min.mjs'))) {
  throw new Error('onnxruntime-web is not installed: (cd bench/peers && npm ci)');
}

const server = await serve(ROOT, { '/__peers.html': '<!doctype html><title>peers</title>' },
  { 'Cross-Origin-Opener-Policy': 'same-origin', 'Cross-Origin-Embedder-Policy': 'require-corp' });
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
  args: ['--no-sandbox', '--disable-gpu', '--disable-background-networking', '--no-first-run'],
});
try {
  const page = await browser.newPage();
  page.on('console', (m) => m.type() === 'error' && console.error(m.text()));
  await page.goto(server.origin + '/__peers.html');
  const report = await page.evaluate(async ({ dir, stage1, stage2, pkg, ORT, rounds, runs, warmup }) => {
    const get = async (u) => {
      const r = await fetch(u);
      if (!r.ok) throw new Error(`${u}: HTTP ${r.status}`);
      return new Uint8Array(await r.arrayBuffer());
    };
    const [s2, s1, inputs, unetOnnx, decOnnx, narrOnnx] = await Promise.all(
      [stage2, stage1, `${dir}/inputs.safetensors`, `${dir}/unet.onnx`, `${dir}/decoder.onnx`, `${dir}/narration.onnx`].map(get));
    // safetensors: u64 header length, the JSON header, then the data
    const n = Number(new DataView(inputs.buffer).getBigUint64(0, true));
    const header = JSON.parse(new TextDecoder().decode(inputs.subarray(8, 8 + n)));
    const tensors = {};
    for (const [k, v] of Object.entries(header)) {
      if (k === '__metadata__') continue;
      const [a, b] = v.data_offsets;
      const bytes = inputs.slice(8 + n + a, 8 + n + b);
      tensors[k] = { dims: v.shape, data: new Float32Array(bytes.buffer) };
    }
    const egopm = await import(`/${pkg}/egopm.js`);
    await egopm.default();
    const ort = await import(`${ORT}ort.wasm.min.mjs`);
    ort.env.wasm.numThreads = 1;
    ort.env.wasm.wasmPaths = ORT;
    const opts = { executionProviders: ['wasm'], graphOptimizationLevel: 'all' };
    const feeds = {
      unet: ['z_t', 't', 'cond', 'z_last', 'maps'],
      decoder: ['z', 'last', 'z_last'],
      narration: ['x', 'past_k', 'past_v'],
    };
    const sessions = { unet: await ort.InferenceSession.create(unetOnnx, opts),
      decoder: await ort.InferenceSession.create(decOnnx, opts), narration: await ort.InferenceSession.create(narrOnnx, opts) };
    const feed = (m) => Object.fromEntries(feeds[m].map((k) => {
      const t = tensors[`${m}.${k}`];
      return [k, new ort.Tensor('float32', t.data, t.dims)];
    }));
    const median = (v) => {
      const s = [...v].sort((a, b) => a - b);
      return s.length % 2 ? s[(s.length - 1) / 2] : 0.5 * (s[s.length / 2 - 1] + s[s.length / 2]);
    };
    const ortDiff = {};
    for (const m of Object.keys(feeds)) {
      const out = (await sessions[m].run(feed(m))).out.data;
      const want = tensors[`${m}.out`].data;
      ortDiff[m] = out.reduce((d, v, i) => Math.max(d, Math.abs(v - want[i])), 0);
    }
    const per = { egopm: [], onnxruntime_web: [] };
    let egopmDiff = null;
    for (let r = 0; r < rounds; r++) {
      const e = JSON.parse(egopm.benchModules(s2, s1, inputs, warmup, runs));
      egopmDiff = Object.fromEntries(Object.keys(feeds).map((m) => [m, e[`${m}_max_diff`]]));
      per.egopm.push(Object.fromEntries(Object.keys(feeds).map((m) => [m, e[m]])));
      const o = {};
      for (const m of Object.keys(feeds)) {
        const f = feed(m);
        const ts = [];
        for (let i = 0; i < warmup + runs; i++) {
          const t0 = performance.now();
          await sessions[m].run(f);
          if (i >= warmup) ts.push(performance.now() - t0);
        }
        o[m] = median(ts);
      }
      per.onnxruntime_web.push(o);
    }
    const ms = Object.fromEntries(Object.entries(per).map(([k, v]) =>
      [k, Object.fromEntries(Object.keys(feeds).map((m) => [m, median(v.map((x) => x[m]))]))]));
    return { ms, per_round: per, max_diff: { egopm: egopmDiff, onnxruntime_web: ortDiff },
      isolated: self.crossOriginIsolated };
  }, { dir: rel(dir), stage1: rel(stage1), stage2: rel(stage2), pkg, ORT, rounds, runs, warmup });
  const ok = Object.values(report.max_diff).every((d) => Object.values(d).every((v) => v <= 1e-4));
  // the machine's speed drifts between rounds: each round's ratio (onnxruntime-web's time over egopm's), then their median
  const med = (v) => {
    const s = [...v].sort((a, b) => a - b);
    return s.length % 2 ? s[(s.length - 1) / 2] : 0.5 * (s[s.length / 2 - 1] + s[s.length / 2]);
  };
  const ratio = Object.fromEntries(['unet', 'decoder', 'narration'].map((m) =>
    [m, med(report.per_round.egopm.map((e, i) => report.per_round.onnxruntime_web[i][m] / e[m]))]));
  console.log(JSON.stringify({ where: 'wasm', pkg, threads: 1, rounds, runs, ms: report.ms, max_diff: report.max_diff,
    outputs_agree: ok, ratio, cross_origin_isolated: report.isolated, browser: browser.version(),
    onnxruntime_web: JSON.parse(fs.readFileSync(path.join(ROOT, 'bench/peers/node_modules/onnxruntime-web/package.json'))).version }));
  process.exitCode = ok ? 0 : 1;
} finally {
  await browser.close();
  await server.close();
}
