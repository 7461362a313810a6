// The wasm half of the benchmark (scripts/bench.sh runs both halves): loads
// pkg/ (the release build, simd128) in headless Chromium, hands it the model
// files and an example window of assets/examples/examples.json (--example ID,
// default push, as `egopm bench`), and prints the report of `egopm::bench`
// (medians per stage, one thread: the page's wasm has no threads) as JSON.
//   node bench/wasm.mjs STAGE1 STAGE2 [--example ID] [--tokenizer F] [--steps N] [--warmup N] [--runs N] [--pkg A,B,…] [--rounds N]
// --tokenizer: the tokenizer the model files go with (default assets/tokenizer.json; as `egopm bench --tokenizer`).
// --pkg names the builds to time (directories of the repository holding egopm.js, default pkg; e.g.
// pkg,pkg-relaxed, or an older commit's build beside this one's): each round runs each of them in turn,
// in one browser, and prints a JSON line per build and round.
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
  return v === undefined ? dflt : Number(v);
};
const exampleId = (() => {
  const i = args.indexOf('--example');
  return i < 0 ? 'push' : args.splice(i, 2)[1];
})();
const tokenizer = (() => {
  const i = args.indexOf('--tokenizer');
  return i < 0 ? 'assets/tokenizer.json' : args.splice(i, 2)[1];
})();
const pkgs = (() => {
  const i = args.indexOf('--pkg');
  return i < 0 ? ['pkg'] : args.splice(i, 2)[1].split(',');
})();
for (const p of pkgs) {
  if (!fs.existsSync(path.join(ROOT, p, 'egopm.js'))) throw new Error(`--pkg ${p}: no ${p}/egopm.js in the repository`);
}
const rounds = opt('--rounds', 1);
const steps = opt('--steps', null);
const warmup = opt('--warmup', 2);
const runs = opt('--runs', 7);
const [stage1 = 'assets/student/stage1.safetensors', stage2 = 'assets/student/stage2.safetensors'] = args;
const rel = (p) => '/' + path.relative(ROOT, path.resolve(p)).split(path.sep).join('/');
const example = JSON.parse(fs.readFileSync(path.join(ROOT, 'assets/examples/examples.json'), 'utf8'))
  .examples.find((e) => e.id === exampleId);
if (!example) throw new Error(`no example ${exampleId} in assets/examples/examples.json`);
for (const p of [stage1, stage2, tokenizer]) {
  if (rel(p).startsWith('/..')) throw new Error(`${p}: the model files must lie inside the repository (it is served)`);
}

const server = await serve(ROOT, { '/__bench.html': '<!doctype html><title>bench</title>', '/favicon.ico': '' });
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
  args: ['--no-sandbox', '--disable-gpu', '--disable-background-networking', '--no-first-run'],
});
try {
  for (let round = 0; round < rounds; round++) {
    for (const pkg of pkgs) {
      const page = await browser.newPage();
      page.on('console', (m) => m.type() === 'error' && console.error(m.text()));
      await page.goto(server.origin + '/__bench.html');
      const report = await page.evaluate(async ({ pkg, files, prompt, boxes, steps, warmup, runs }) => {
        const egopm = await import(`/${pkg}/egopm.js`);
        await egopm.default();
        const get = async (u) => {
          const r = await fetch(u);
          if (!r.ok) throw new Error(`${u}: HTTP ${r.status}`);
          return new Uint8Array(await r.arrayBuffer());
        };
        const [s1, tok, s2, prev, last] = await Promise.all(files.map(get));
        return JSON.parse(egopm.bench(s1, tok, s2, prev, last, prompt, boxes, steps ?? undefined, warmup, runs));
      }, { pkg, files: [rel(stage1), rel(tokenizer), rel(stage2), ...example.frames.map((f) => `/assets/examples/${f}`)],
        prompt: example.prompt, boxes: JSON.stringify(example.boxes.map((b) => [b])), steps, warmup, runs });
      await page.close();
      console.log(JSON.stringify({ ...report, example: exampleId, threads: 1, where: 'wasm', pkg, round, browser: browser.version(),
        stage1_file: stage1, stage2_file: stage2, tokenizer_file: tokenizer }));
    }
  }
} finally {
  await browser.close();
  await server.close();
}
