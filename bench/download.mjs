// What the demo page downloads until its model has loaded: every response body the page and its
// worker receive in headless Chromium, summed (the big ones listed). Needs pkg/ and pkg-viewer/
// (bash scripts/serve.sh or scripts/test.sh builds them) and tests/e2e's npm packages.
//   node bench/download.mjs [ROOT]      # ROOT: a checkout to serve (default: this one)
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from '../tests/e2e/node_modules/playwright-core/index.mjs';
import { serve } from '../tests/e2e/serve.mjs';

const ROOT = path.resolve(process.argv[2] ?? path.join(path.dirname(fileURLToPath(import.meta.url)), '..'));
const server = await serve(ROOT, {});
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
  args: ['--no-sandbox', '--disable-gpu', '--disable-background-networking', '--disable-component-update',
    '--no-first-run', '--disable-sync', '--enable-unsafe-webgpu'],
});
const ctx = await browser.newContext();
const sizes = [];
ctx.on('response', async (r) => {
  try {
    sizes.push([r.url().replace(server.origin, ''), (await r.body()).length]);
  } catch { /* a redirect or an aborted request has no body */ }
});
const page = await ctx.newPage();
await page.goto(server.origin + '/index.html');
await page.evaluate(() => new Promise((res, rej) => {
  const m = /** @type {any} */ (document.querySelector('ego-pm'));
  if (m.loaded) return res(undefined);
  m.addEventListener('load', res, { once: true });
  m.addEventListener('error', (e) => rej(new Error(e.detail.message)), { once: true });
}));
await page.waitForTimeout(1500); // responses still being read
for (const [u, n] of sizes.filter((s) => s[1] > 100_000)) console.log(`${u} ${n}`);
console.log(`${sizes.length} responses, ${sizes.reduce((a, s) => a + s[1], 0)} bytes`);
await browser.close();
await server.close();
