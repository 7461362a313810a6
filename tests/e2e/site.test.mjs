// The static site (scripts/site.sh): the folder it writes, served under a
// sub-path of a plain static host (no COOP/COEP or other special headers,
// no rewrites), runs the demo page, and the widget embeds from a page in
// another folder of the same host with the snippet of web/embed.html; the
// same folder as an npm package (`--package`, `npm pack`), installed into a
// scratch project, runs from its node_modules.
// Run: node --test tests/e2e/ (after the wasm packages are built).
import { test, before, after } from 'node:test';
import assert from 'node:assert/strict';
import { execFile } from 'node:child_process';
import fs from 'node:fs/promises';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { promisify } from 'node:util';
import { chromium } from 'playwright-core';
import { serve, modelLoaded } from './serve.mjs';

const ROOT = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '../..');
const SUB = '/lab/ego-pm/';
let browser, server, host;

before(async () => {
  host = await fs.mkdtemp(path.join(os.tmpdir(), 'egopm-site-'));
  const site = path.join(host, ...SUB.split('/').filter(Boolean));
  const { stdout } = await promisify(execFile)('bash', ['scripts/site.sh', site, '--no-build', '--package'], { cwd: ROOT });
  console.log(`# ${stdout.trim()}`);
  const embed = await fs.readFile(path.join(ROOT, 'web/embed.html'), 'utf8');
  const snippet = embed.match(/<pre id="snippet">([\s\S]*?)<\/pre>/)[1]
    .replaceAll('&lt;', '<').replaceAll('&gt;', '>').replaceAll('&quot;', '"').replaceAll('&amp;', '&');
  await fs.mkdir(path.join(host, 'people/someone'), { recursive: true });
  await fs.writeFile(path.join(host, 'people/someone/page.html'),
    `<!doctype html><html><body><h1>a project page</h1>\n${snippet.replaceAll('https://YOUR-HOST/egopm', SUB.replace(/\/$/, ''))}\n</body></html>`);
  server = await serve(host);
  browser = await chromium.launch({
    executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
    args: ['--no-sandbox', '--disable-gpu', '--disable-background-networking', '--disable-component-update', '--no-first-run'],
  });
});

after(async () => {
  await browser?.close();
  await server?.close();
  if (host) await fs.rm(host, { recursive: true, force: true });
});

/** A page of the host that fails on any failed or outside request. */
async function open(url) {
  const ctx = await browser.newContext();
  const bad = [];
  ctx.on('response', (r) => { if (r.status() >= 400) bad.push(`${r.status()} ${r.url()}`); });
  ctx.on('request', (r) => { if (!r.url().startsWith(server.origin) && !/^(blob|data):/.test(r.url())) bad.push(`outside: ${r.url()}`); });
  const page = await ctx.newPage();
  const errors = [];
  page.on('pageerror', (e) => errors.push(String(e)));
  await page.goto(server.origin + url);
  await modelLoaded(page);
  return { ctx, page, bad, errors };
}

test(`the site from scripts/site.sh works under a sub-path (${SUB}) with no special headers`, async () => {
  const { ctx, page, bad, errors } = await open(`${SUB}index.html`);
  const done = page.evaluate(() => new Promise((res, rej) => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    m.addEventListener('prediction', (e) => res(e.detail), { once: true });
    m.addEventListener('error', (e) => rej(new Error(e.detail.message)), { once: true });
  }));
  await page.click('#gallery button[data-example="push"]');
  const r = /** @type {any} */ (await done);
  assert.equal(r.states.length, 2);
  assert.equal(r.frames.length, 2);
  assert.deepEqual(bad, []);
  assert.deepEqual(errors, []);
  await ctx.close();
});

test('the widget embeds from a page in another folder of the same host with the snippet', async () => {
  const { ctx, page, bad, errors } = await open('/people/someone/page.html');
  const r = await page.evaluate(async (sub) => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const get = async (f) => (await fetch(`${sub}assets/examples/${f}`)).blob();
    const p = await m.predict({ frames: [await get('push-t0.png'), await get('push-t1.png')], prompt: 'push the puck to the goal' });
    return { states: p.states.length, model: m.modelUrl };
  }, SUB);
  assert.equal(r.states, 2);
  assert.equal(new URL(r.model).pathname, `${SUB}assets/model.json`, 'the model comes from beside the widget');
  assert.deepEqual(bad, []);
  assert.deepEqual(errors, []);
  await ctx.close();
});

test('the npm package: `npm pack` of the site, installed into a scratch project, runs from node_modules with its types', async () => {
  const site = path.join(host, ...SUB.split('/').filter(Boolean));
  const run = (cmd, args, cwd) => promisify(execFile)(cmd, args, { cwd });
  const scratch = path.join(host, 'scratch');
  await fs.mkdir(scratch, { recursive: true });
  const { stdout } = await run('npm', ['pack', site, '--pack-destination', scratch, '--silent'], scratch);
  const tarball = path.join(scratch, stdout.trim().split('\n').at(-1));
  await fs.writeFile(path.join(scratch, 'package.json'), JSON.stringify({ name: 'scratch', private: true, type: 'module' }));
  await run('npm', ['install', '--no-audit', '--no-fund', '--offline', tarball], scratch);
  const pkg = path.join(scratch, 'node_modules/egopm-widget');
  const manifest = JSON.parse(await fs.readFile(path.join(pkg, 'package.json'), 'utf8'));
  const types = await fs.readFile(path.join(pkg, manifest.exports['.'].types), 'utf8');
  assert.match(types, /export class EgoPm extends HTMLElement/);
  assert.match(types, /reimagine\(actions: \(number\[\]\[\] \| null\)\[\]\)/);
  // the package's own entry resolves (as a bundler would) to the widget
  const entry = path.join(pkg, manifest.exports['.'].default);
  assert.ok((await fs.readFile(entry, 'utf8')).includes("customElements.define('ego-pm'"));
  await fs.writeFile(path.join(scratch, 'index.html'),
    '<!doctype html><html><body><script type="module" src="node_modules/egopm-widget/web/ego-pm.js"></script><ego-pm></ego-pm></body></html>');
  const { ctx, page, bad, errors } = await open('/scratch/index.html');
  const n = await page.evaluate(async () => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const get = async (f) => (await fetch(`node_modules/egopm-widget/assets/examples/${f}`)).blob();
    return (await m.predict({ frames: [await get('push-t0.png'), await get('push-t1.png')], prompt: 'push the puck to the goal' })).states.length;
  });
  assert.equal(n, 2);
  assert.deepEqual(bad, []);
  assert.deepEqual(errors, []);
  await ctx.close();
});
