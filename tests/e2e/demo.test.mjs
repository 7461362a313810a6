// End-to-end: the demo page and the embed snippet in headless Chromium
// (Debian's, driven by playwright-core). Waits on the widget's events,
// never on a fixed sleep; records every network request and fails on any
// outside the page's origin. Screenshots go to $EGOPM_ARTIFACTS (default
// out/e2e/). Run: node --test tests/e2e/
import { test, before, after } from 'node:test';
import assert from 'node:assert/strict';
import crypto from 'node:crypto';
import fs from 'node:fs/promises';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';
import { serve, modelLoaded } from './serve.mjs';

const ROOT = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '../..');
const ART = process.env.EGOPM_ARTIFACTS ?? path.join(ROOT, 'out/e2e');
const EX = path.join(ROOT, 'assets/examples');
/** @type {import('playwright-core').Browser} */
let browser;
/** @type {{origin: string, close: () => Promise<void>}} */
let server;

before(async () => {
  const embed = await fs.readFile(path.join(ROOT, 'web/embed.html'), 'utf8');
  const m = embed.match(/<pre id="snippet">([\s\S]*?)<\/pre>/);
  assert.ok(m, 'web/embed.html has a <pre id="snippet">');
  const snippet = m[1].replaceAll('&lt;', '<').replaceAll('&gt;', '>').replaceAll('&quot;', '"').replaceAll('&amp;', '&');
  // a manifest whose Stage I checksum does not match its file (the failed-load case)
  const manifest = JSON.parse(await fs.readFile(path.join(ROOT, 'assets/model.json'), 'utf8'));
  for (const f of Object.values(manifest.files)) f.path = `/assets/${f.path}`;
  manifest.files.stage1.sha256 = '0'.repeat(64);
  // a generative model: the tiny rectified-flow fixtures (random weights, 128x128 frames, guidance on)
  const file = async (p) => {
    const b = await fs.readFile(path.join(ROOT, p));
    return { path: `/${p}`, bytes: b.length, sha256: crypto.createHash('sha256').update(b).digest('hex') };
  };
  const flow = {
    format: 'egopm-model', version: 1, files: {
      stage1: await file('crate/tests/fixtures/stage1_tiny_cosmo.safetensors'),
      stage2: await file('crate/tests/fixtures/stage2_tiny_flow.safetensors'),
      tokenizer: await file('assets/tokenizer.json'),
    },
  };
  server = await serve(ROOT, {
    '/__host.html': `<!doctype html><html><body><h1>another project's page</h1>\n${snippet.replaceAll('https://YOUR-HOST/egopm', '')}\n</body></html>`,
    '/__bad/model.json': JSON.stringify(manifest),
    '/__flow/model.json': JSON.stringify(flow),
    '/__flow.html': '<!doctype html><html><head><link rel="icon" href="data:,"></head><body>' +
      '<script type="module" src="/web/ego-pm.js"></script>' +
      '<ego-pm model="/__flow/model.json" controls seed="0"></ego-pm></body></html>',
  });
  await fs.mkdir(ART, { recursive: true });
  browser = await chromium.launch({
    executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
    args: ['--no-sandbox', '--disable-gpu', '--disable-background-networking', '--disable-component-update',
      '--no-first-run', '--disable-sync', '--enable-unsafe-webgpu'],
  });
});

after(async () => {
  await browser?.close();
  await server?.close();
});

/** A page that records every request and page error; `init` runs in it before its scripts. */
async function open(url, init = undefined) {
  const ctx = await browser.newContext({ viewport: { width: 1000, height: 1100 } });
  const requests = [];
  const errors = [];
  ctx.on('request', (r) => requests.push(r.url()));
  if (init) await ctx.addInitScript(init);
  const page = await ctx.newPage();
  page.on('pageerror', (e) => errors.push(String(e)));
  page.on('console', (m) => m.type() === 'error' && errors.push(m.text()));
  await page.goto(server.origin + url);
  // the model loads (download, checksum, Cache API, wasm)
  await modelLoaded(page);
  return { ctx, page, requests, errors };
}

/** Resolves with the prediction and every step event, rejects on an error event. */
function collect(page) {
  return page.evaluate(() => new Promise((res, rej) => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const steps = [];
    const onStep = (e) => steps.push([e.detail.frame, e.detail.index, e.detail.total]);
    m.addEventListener('step', onStep);
    m.addEventListener('prediction', (e) => {
      m.removeEventListener('step', onStep);
      const d = e.detail;
      res({ steps, n: d.steps, states: d.states, frames: !!d.frames, timings: d.timings_ms });
    }, { once: true });
    m.addEventListener('error', (e) => rej(new Error(`${e.detail.kind}: ${e.detail.message}`)), { once: true });
  }));
}

/** The push example through the page's controls (both frames, the prompt, Run) -> what `collect` resolves with. */
async function predictPush(page) {
  await page.setInputFiles('#file0', path.join(EX, 'push-t0.png'));
  await page.setInputFiles('#file1', path.join(EX, 'push-t1.png'));
  await page.fill('#prompt', 'push the puck to the goal');
  const done = collect(page);
  await page.click('#run');
  return done;
}

/**
 * With the pointer down, pointer moves from (x, y) by dx frame widths (`unit` CSS pixels each) every 8 ms for
 * `ms` (as a 120 Hz pointer does), dispatched in the page so the re-renders, not the test's round trips, set the
 * pace; resolves once the last position is drawn with [[start time, re-imagined count], [end time, count,
 * the worker's timings of each re-imagined prediction]].
 */
function sweep(page, { x, y, dx, unit, ms }) {
  return page.evaluate(({ x, y, dx, unit, ms }) => new Promise((res) => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const c = m.viewer.canvas;
    const start = [performance.now(), m.reimagined];
    const worker = [];
    m.addEventListener('prediction', (e) => worker.push(e.detail.timings_ms));
    const tick = setInterval(() => {
      const f = Math.min(1, (performance.now() - start[0]) / ms);
      c.dispatchEvent(new PointerEvent('pointermove', { clientX: x + dx * unit * f, clientY: y, bubbles: true, composed: true, pointerId: 1 }));
      if (f >= 1) {
        clearInterval(tick);
        // the last position is drawn once the queue drains
        const wait = () => (m.reimagining || m.running ? setTimeout(wait, 2) : res([start, [performance.now(), m.reimagined, worker]]));
        wait();
      }
    }, 8);
  }), { x, y, dx, unit, ms });
}

/** Resolves with the next error event's detail. */
function nextError(page) {
  return page.evaluate(() => new Promise((res) => {
    document.querySelector('ego-pm').addEventListener('error', (e) => res(/** @type {any} */ (e).detail), { once: true });
  }));
}

function checkPrediction(r) {
  assert.equal(r.states.length, 2);
  for (const s of r.states) {
    assert.ok(s.boxes.length >= 1 && s.boxes[0].every((v) => v >= 0 && v <= 1), JSON.stringify(s.boxes));
    assert.ok(s.narration.length > 0);
  }
  if (r.frames) {
    const want = [0, 1].flatMap((f) => Array.from({ length: r.n }, (_, i) => [f, i, r.n]));
    assert.deepEqual(r.steps, want, 'a step event for every denoising step of t = 2, then t = 3');
  }
}

test('demo page: upload two frames, prompt, Run: boxes, narration, every step; bad input; only its origin', async () => {
  const { ctx, page, requests, errors } = await open('/index.html');
  await page.setInputFiles('#file0', path.join(EX, 'push-t0.png'));
  await page.setInputFiles('#file1', path.join(EX, 'push-t1.png'));
  await page.fill('#prompt', 'push the puck to the goal');
  let done = collect(page);
  await page.click('#run');
  const r = await done;
  checkPrediction(r);
  const narration = await page.locator('ego-pm .narration').textContent();
  assert.ok(narration.includes(r.states[0].narration), narration);
  assert.match(await page.locator('ego-pm .timings').textContent(), /Stage I \d+ ms/);
  await page.screenshot({ path: path.join(ART, 'demo.png'), fullPage: true });
  console.log(`# demo prediction: ${JSON.stringify(r.states.map((s) => s.narration))}; timings ${JSON.stringify(r.timings)}`);

  // bad input: a text file, headers over 20 megapixels (25 and 900: the message the CLI gives, not the
  // decoder's allocation limit), an empty prompt; the page keeps working
  for (const [file, want] of [['not-an-image.png', /not an image/], ['huge-header.png', /megapixels are refused/],
    ['huge-900mp.png', /30000x30000 is 900\.0 megapixels; images over 20 megapixels are refused/]]) {
    await page.setInputFiles('#file0', path.join(ROOT, 'tests/fixtures', file));
    const err = nextError(page);
    await page.click('#run');
    const e = await err;
    assert.equal(e.kind, 'input');
    assert.match(e.message, want);
    assert.match(await page.locator('ego-pm .message').textContent(), want);
  }
  await page.setInputFiles('#file0', path.join(EX, 'push-t0.png'));
  await page.fill('#prompt', '   ');
  const err = nextError(page);
  await page.click('#run');
  assert.match((await err).message, /prompt is empty/);
  // a gallery example still runs after the errors
  done = collect(page);
  await page.click('#gallery button[data-example="door-open"]');
  checkPrediction(await done);
  await page.screenshot({ path: path.join(ART, 'demo-example.png'), fullPage: true });

  // Cancel at once: Run, then in the same task a second predict (refused as busy) and cancel(), while the run's
  // frames are still being read: the widget answers `cancelled` itself and nothing reaches the worker
  const early = await page.evaluate(() => new Promise((res, rej) => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const no = () => rej(new Error('the run was not cancelled'));
    m.addEventListener('prediction', no, { once: true });
    m.addEventListener('cancelled', (/** @type {any} */ e) => { m.removeEventListener('prediction', no); res(e.detail); }, { once: true });
    /** @type {any} */ (document.querySelector('#run')).click();
    const busy = m.predict({ frames: [new Blob(), new Blob()], prompt: 'x' });
    m.cancel();
    busy.then(() => rej(new Error('a second run was accepted')), (/** @type {any} */ e) => e.kind === 'busy' || rej(new Error(`the second run: ${e.kind}`)));
  }));
  assert.equal(early.type, 'cancelled');
  assert.match(await page.locator('ego-pm .status').textContent(), /cancelled/);

  // Cancel between two steps: a 12-state rollout cancelled at its first step (hundreds of ms of work left, so
  // the cancel is in before it ends) stops with `cancelled`, before its last step
  const mid = await page.evaluate(async () => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const blob = async (/** @type {string} */ n) => (await fetch(`assets/examples/${n}`)).blob();
    const frames = [await blob('door-open-t0.png'), await blob('door-open-t1.png')];
    const steps = [];
    const onStep = (/** @type {any} */ e) => { if (steps.push(e.detail.frame) === 1) m.cancel(); };
    m.addEventListener('step', onStep);
    try {
      await m.predict({ frames, prompt: 'open the door', states: 12 });
      return { kind: 'prediction', steps };
    } catch (/** @type {any} */ e) {
      return { kind: e.kind, steps };
    } finally {
      m.removeEventListener('step', onStep);
    }
  });
  console.log(`# cancel: at once, answered by the widget; at the first step of a 12-state rollout, after the steps of states ${JSON.stringify(mid.steps)}`);
  assert.equal(mid.kind, 'cancelled', JSON.stringify(mid));
  assert.ok(mid.steps.length >= 1 && Math.max(...mid.steps) < 11, `it stopped before the last state's step: steps of the states ${mid.steps}`);
  done = collect(page);
  await page.click('#run');
  checkPrediction(await done);

  const outside = requests.filter((u) => !u.startsWith(server.origin + '/') && !u.startsWith('blob:') && !u.startsWith('data:'));
  assert.deepEqual(outside, [], 'requests outside the page origin');
  assert.ok(requests.some((u) => u.endsWith('/assets/student/stage1.safetensors')), 'the weights came from the page origin');
  assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
  await ctx.close();
});

/**
 * The gripper's centre in `frame` (size² RGBA), found by matching its look in `ref` (the pixels inside
 * `box`) within `radius` (normalized) of the box: the position of least squared difference (as
 * egopm's steering test locates it, crate/src/eval/steering.rs). -> normalized [x, y] of the centre.
 */
function locate(frame, ref, box, size, radius) {
  const [x0, y0] = [Math.floor(box[0] * size), Math.floor(box[1] * size)];
  const [x1, y1] = [Math.min(size, Math.ceil(box[2] * size)), Math.min(size, Math.ceil(box[3] * size))];
  const [w, h, r] = [Math.max(1, x1 - x0), Math.max(1, y1 - y0), Math.round(radius * size)];
  let best = [Infinity, x0, y0];
  for (let oy = Math.max(0, y0 - r); oy <= Math.min(size - h, y0 + r); oy++) {
    for (let ox = Math.max(0, x0 - r); ox <= Math.min(size - w, x0 + r); ox++) {
      let d = 0;
      for (let y = 0; y < h; y++) {
        for (let x = 0; x < w; x++) {
          for (let c = 0; c < 3; c++) {
            const e = frame[((oy + y) * size + ox + x) * 4 + c] - ref[((y0 + y) * size + x0 + x) * 4 + c];
            d += e * e;
          }
        }
      }
      if (d < best[0]) best = [d, ox, oy];
    }
  }
  return [(best[1] + w / 2) / size, (best[2] + h / 2) / size];
}

test('counterfactual drag: the t=2 box dragged, the frames re-imagined while it moves (rate measured), the drawn gripper follows; Reset restores them exactly', async () => {
  const { ctx, page, errors } = await open('/index.html');
  checkPrediction(await predictPush(page));
  // where t=2's box sits on the viewer's t=2 panel, in page coordinates (the layout is the scene's: pick() agrees)
  const at = await page.evaluate(() => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    m.viewer.canvas.scrollIntoView({ block: 'center' }); // the gallery's rows may push it below the fold
    const c = m.viewer.canvas, r = c.getBoundingClientRect(), side = m.viewer.scene.panel();
    const b = m.base.states[0].boxes[0];
    const [sx, sy] = [r.width / c.width, r.height / c.height];
    const x = r.left + (side + 6 + (b[0] + b[2]) / 2 * side) * sx, y = r.top + (14 + (b[1] + b[3]) / 2 * side) * sy;
    return { x, y, cssPerUnit: side * sx, pick: m.viewer.pick(x, y), pixels: Array.from(m.viewer.pixels().data) };
  });
  assert.equal(at.pick?.panel, 1, JSON.stringify(at.pick));
  assert.equal(at.pick?.state, 0, JSON.stringify(at.pick));
  // drag left by 0.15 of the frame: the pointer goes down on the box, then moves for 2 s (`sweep`). Left, because
  // the shipped student follows a moved box in only some directions (on this example left and down by 0.15, not
  // right: docs/RESULTS.md, "The page's interactive features")
  const DX = -0.15;
  await page.mouse.move(at.x, at.y);
  await page.mouse.down();
  const [t0, t1] = await sweep(page, { x: at.x, y: at.y, dx: DX, unit: at.cssPerUnit, ms: 2000 });
  await page.mouse.up();
  assert.ok(t1[2].length > 0, `no re-imagined prediction arrived during the drag (${t1[1] - t0[1]} re-imagined)`);
  const rate = (t1[1] - t0[1]) / ((t1[0] - t0[0]) / 1000);
  const med = (v) => [...v].sort((a, b) => a - b)[v.length >> 1];
  console.log(`# drag: ${t1[1] - t0[1]} re-imagined frames in ${(t1[0] - t0[0]).toFixed(0)} ms: ${rate.toFixed(1)} re-renders a second ` +
    `(the worker's time a re-imagined prediction, medians: ${['stage1', 'denoise', 'decode', 'total'].map((k) => `${k} ${med(t1[2].map((t) => t[k])).toFixed(1)}`).join(', ')} ms)`);
  // the rate is a measurement (docs/RESULTS.md), not a timed assertion: what is asserted is that the frames were
  // re-imagined while the pointer moved, not only once it stopped
  assert.ok(t1[1] - t0[1] >= 5, `re-imagined ${t1[1] - t0[1]} times during a 2 s drag`);
  const r = await page.evaluate(() => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    return { base: m.base.states[0].boxes[0], moved: m.shown.states[0].boxes[0], edit: m.edits[0][0], size: m.shown.size,
             before: Array.from(m.base.frames[0]), after: Array.from(m.shown.frames[0]), id: m.shown.id, baseId: m.base.id };
  });
  assert.notEqual(r.id, r.baseId, 'the shown prediction is a re-imagined one');
  assert.ok(Math.abs(r.moved[0] - r.base[0] - DX) < 0.02 && Math.abs(r.moved[1] - r.base[1]) < 1e-6, `t=2 box ${r.base} -> ${r.moved}`);
  assert.ok(r.moved.every((v, k) => Math.abs(v - r.edit[k]) < 1e-6), `Stage II drew the dragged box (${r.moved} for ${r.edit}; f32 in the worker)`);
  // the gripper drawn at t=2, located by its look in the model's own t=2 frame
  const [gx0, gy0] = locate(r.before, r.before, r.base, r.size, 0.3);
  const [gx, gy] = locate(r.after, r.before, r.base, r.size, 0.3);
  console.log(`# drag: the drawn gripper moved ${(gx - gx0).toFixed(3)}, ${(gy - gy0).toFixed(3)} for a box moved ${DX}, 0`);
  assert.ok((gx - gx0) / DX > 1 / 3 && Math.abs(gy - gy0) < Math.abs(DX) / 2, `the drawn gripper moved ${gx - gx0}, ${gy - gy0}`);
  await page.screenshot({ path: path.join(ART, 'drag.png'), fullPage: true });
  // Reset: the model's own prediction, the viewer's pixels exactly as before the drag
  await page.click('ego-pm button[name=reset]');
  const back = await page.evaluate(() => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    return { same: m.shown === m.base, edits: m.edits.length, pixels: Array.from(m.viewer.pixels().data) };
  });
  assert.ok(back.same && back.edits === 0);
  assert.ok(back.pixels.length === at.pixels.length && back.pixels.every((v, i) => v === at.pixels[i]), 'Reset restores the frames and boxes exactly');
  assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
  await ctx.close();
});

test('the hand\'s motion drawn on the input frame: t=2\'s box moved by half the stroke, t=3\'s by all of it, the frames re-imagined while it is drawn', async () => {
  const { ctx, page, errors } = await open('/index.html');
  checkPrediction(await predictPush(page));
  // a point of the input panel off every box, and the panel's scale
  const at = await page.evaluate(() => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    m.viewer.canvas.scrollIntoView({ block: 'center' });
    const c = m.viewer.canvas, r = c.getBoundingClientRect(), side = m.viewer.scene.panel();
    const [sx, sy] = [r.width / c.width, r.height / c.height];
    for (const [u, v] of [[0.7, 0.75], [0.75, 0.3], [0.3, 0.8], [0.8, 0.8]]) {
      const x = r.left + u * side * sx, y = r.top + (14 + v * side) * sy;
      const p = m.viewer.pick(x, y);
      if (p && p.panel === 0 && (p.state === null || p.state === undefined)) return { x, y, u: p.x, v: p.y, unit: side * sx };
    }
    return null;
  });
  assert.ok(at, 'a point on the input frame off the boxes');
  const DX = -0.15;
  await page.mouse.move(at.x, at.y);
  await page.mouse.down();
  const [t0, t1] = await sweep(page, { x: at.x, y: at.y, dx: DX, unit: at.unit, ms: 1000 });
  await page.mouse.up();
  console.log(`# path: ${t1[1] - t0[1]} re-imagined predictions while a 1 s path was drawn (${((t1[1] - t0[1]) / ((t1[0] - t0[0]) / 1000)).toFixed(1)} a second)`);
  assert.ok(t1[1] - t0[1] >= 3, `re-imagined ${t1[1] - t0[1]} times while the path was drawn`);
  const r = await page.evaluate(() => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const c = (/** @type {number[]} */ b) => [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2];
    return { shown: m.shown.states.map((/** @type {any} */ s) => c(s.boxes[0])), base: m.base.states.map((/** @type {any} */ s) => s.boxes[0]),
             from: c(m.base.states[0].boxes[0]), inputBoxes: m.baseRequest?.boxes ?? null,
             moved: m.shown.states.map((/** @type {any} */ s) => s.boxes[0]), changed: m.shown.frames[1].some((/** @type {number} */ v, /** @type {number} */ i) => v !== m.base.frames[1][i]),
             id: m.shown.id, baseId: m.base.id };
  });
  assert.notEqual(r.id, r.baseId, 'the shown prediction is a re-imagined one');
  // no input boxes were given: the motion starts from the model's own t=2 box; the boxes keep the model's sizes,
  // their centres moved by half the stroke and by all of it (inside the frame)
  assert.equal(r.inputBoxes, null);
  const within = (c, half) => Math.min(Math.max(c, half), 1 - half);
  for (const [k, f] of [[0, 0.5], [1, 1]]) {
    const b = r.base[k];
    const want = [within(r.from[0] + DX * f, (b[2] - b[0]) / 2), within(r.from[1], (b[3] - b[1]) / 2)];
    assert.ok(Math.abs(r.shown[k][0] - want[0]) < 0.01 && Math.abs(r.shown[k][1] - want[1]) < 0.01,
      `t=${k + 2}'s box centred at ${r.shown[k]}, the path's point ${want}`);
    assert.ok(Math.abs((r.moved[k][2] - r.moved[k][0]) - (r.base[k][2] - r.base[k][0])) < 1e-5, 'the box keeps its width');
  }
  assert.ok(r.changed, 't=3 drawn under the path');
  await page.screenshot({ path: path.join(ART, 'path.png'), fullPage: true });
  assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
  await ctx.close();
});

test('dream on: a 12-state rollout plays in a filmstrip; its GIF decodes to 13 frames (t=1 and t=2 … t=13), the strip and JSON export', async () => {
  const { ctx, page, errors } = await open('/index.html');
  checkPrediction(await predictPush(page));
  let done = collect(page);
  await page.fill('ego-pm input[name=states]', '12');
  await page.click('ego-pm button[name=dream]');
  const r = await done;
  assert.equal(r.states.length, 12);
  assert.equal(await page.locator('ego-pm .strip .frames canvas').count(), 12);
  // play: the player steps through the states
  await page.click('ego-pm button[name=play]');
  await page.waitForFunction(() => /** @type {any} */ (document.querySelector('ego-pm')).strip.at >= 2);
  await page.click('ego-pm button[name=play]');
  assert.match(await page.locator('ego-pm .strip span.at').textContent(), /of t=2…t=13/);
  await page.screenshot({ path: path.join(ART, 'filmstrip.png'), fullPage: true });
  const files = await page.evaluate(async () => {
    const f = await /** @type {any} */ (document.querySelector('ego-pm')).exportFiles();
    return { gif: Array.from(f.gif), png: Array.from(f.png.slice(0, 8)), json: JSON.parse(f.json) };
  });
  assert.equal(gifFrames(Uint8Array.from(files.gif)), 13, 'the GIF: t=1 and the 12 predicted states');
  assert.deepEqual(files.png, [137, 80, 78, 71, 13, 10, 26, 10], 'a PNG strip');
  assert.equal(files.json.states, 12);
  assert.equal(files.json.narration.length, 12);
  // the download buttons hand the same files to the browser
  const [dl] = await Promise.all([page.waitForEvent('download'), page.click('ego-pm button[name=gif]')]);
  assert.equal(dl.suggestedFilename(), 'egopm-rollout.gif');
  assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
  await ctx.close();
});

/** The number of frames (image descriptors) in a GIF, walking its blocks. @param {Uint8Array} b */
function gifFrames(b) {
  assert.equal(String.fromCharCode(...b.slice(0, 6)), 'GIF89a');
  let p = 13;
  if (b[10] & 0x80) p += 3 * (1 << ((b[10] & 7) + 1)); // the global colour table
  const subBlocks = () => { while (b[p] !== 0) p += b[p] + 1; p += 1; };
  let n = 0;
  for (;;) {
    const t = b[p++];
    if (t === 0x3b) return n; // trailer
    if (t === 0x21) { p += 1; subBlocks(); continue; } // an extension: its label, then sub-blocks
    assert.equal(t, 0x2c, `a GIF block at byte ${p - 1}`);
    const packed = b[p + 8];
    p += 9;
    if (packed & 0x80) p += 3 * (1 << ((packed & 7) + 1)); // a local colour table
    p += 1; // LZW minimum code size
    subBlocks();
    n++;
  }
}

/** A photograph that scikit-image ships (the venv scripts/setup.sh makes), for the out-of-domain warning. */
async function photo(name) {
  const venv = path.join(process.env.EGOPM_CACHE ?? path.join(os.homedir(), '.cache/egopm'), 'venv/lib');
  for (const py of await fs.readdir(venv)) {
    const p = path.join(venv, py, 'site-packages/skimage/data', name);
    if (await fs.stat(p).then(() => true, () => false)) return p;
  }
  throw new Error(`no skimage/data/${name} in ${venv}: run scripts/setup.sh (tools/photos/requirements.txt)`);
}

test('a generative model in the page: each step\'s preview differs from the one before and the last is the frame; Try again draws another future; Futures shows 4 side by side with a spread map', async () => {
  // the tiny flow fixtures (random weights): what is checked is the sampler's plumbing, not what it draws
  const { ctx, page, errors } = await open('/__flow.html');
  const r = await page.evaluate(async () => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const blob = async (u) => (await fetch(u)).blob();
    const frames = [await blob('/assets/examples/push-t0.png'), await blob('/assets/examples/push-t1.png')];
    const previews = [];
    const onStep = (e) => { if (e.detail.frame === 0) previews.push(Array.from(e.detail.rgba)); };
    m.addEventListener('step', onStep);
    const first = await m.predict({ frames, prompt: 'push the puck to the goal' });
    m.removeEventListener('step', onStep);
    const next = new Promise((res) => m.addEventListener('prediction', (e) => res(e.detail), { once: true }));
    m.tryAgain();
    const again = await next;
    const fut = await m.futures(4);
    const shown = m.shadowRoot.querySelectorAll('.futures canvas').length;
    const diff = (a, b) => a.reduce((s, v, i) => s + Math.abs(v - b[i]), 0) / a.length;
    return {
      size: first.size, steps: previews.length, seeds: [first.seed, again.seed], fseeds: fut.seeds, shown,
      consecutive: previews.slice(1).map((p, i) => diff(p, previews[i])),
      lastVsFrame: diff(previews[previews.length - 1], Array.from(first.frames[0])),
      againVsFirst: diff(Array.from(again.frames[0]), Array.from(first.frames[0])),
      spread: fut.spread.reduce((s, v, i) => (i % 4 === 3 ? s : s + v), 0) / (fut.spread.length * 0.75),
    };
  });
  console.log(`# generative: ${r.steps} previews of t=2 at ${r.size}x${r.size}, consecutive mean |Δ| ` +
    `${r.consecutive.map((d) => d.toFixed(1)).join(', ')}; Try again ${r.againVsFirst.toFixed(1)} from the first; spread ${r.spread.toFixed(1)}`);
  assert.equal(r.size, 128);
  assert.ok(r.steps >= 2, `${r.steps} previews`);
  assert.ok(r.consecutive.every((d) => d > 0.01), `each preview differs from the one before: ${r.consecutive}`);
  assert.ok(r.lastVsFrame < 0.5, `the last preview is the frame (${r.lastVsFrame})`);
  assert.ok(r.againVsFirst > 1 && r.seeds[1] === r.seeds[0] + 1, `Try again: seed ${r.seeds}, ${r.againVsFirst} apart`);
  assert.equal(r.fseeds.length, 4);
  assert.equal(r.shown, 5, 'four futures and the spread map');
  assert.ok(r.spread > 1, `the spread map shows where the futures differ (${r.spread})`);
  await page.screenshot({ path: path.join(ART, 'page-futures.png') });
  assert.deepEqual(errors, []);
  await ctx.close();
});

test('out-of-domain warning: two photographs are flagged beside the prediction; the simulated example is not', async () => {
  const { ctx, page, errors } = await open('/index.html');
  const warning = page.locator('ego-pm .ood');
  await page.setInputFiles('#file0', await photo('coffee.png'));
  await page.setInputFiles('#file1', await photo('chelsea.png'));
  await page.fill('#prompt', 'pick up the cup');
  let done = page.evaluate(() => new Promise((res) => document.querySelector('ego-pm').addEventListener('prediction', (e) => res(e.detail), { once: true })));
  await page.click('#run');
  let r = /** @type {any} */ (await done);
  assert.ok(r.ood?.flagged, JSON.stringify(r.ood));
  assert.ok(await warning.isVisible());
  assert.match(await warning.textContent(), /do not look like the scenes the model was trained on.*likely meaningless/);
  await page.screenshot({ path: path.join(ART, 'ood-warning.png'), fullPage: true });
  await page.setInputFiles('#file0', path.join(EX, 'push-t0.png'));
  await page.setInputFiles('#file1', path.join(EX, 'push-t1.png'));
  await page.fill('#prompt', 'push the puck to the goal');
  done = page.evaluate(() => new Promise((res) => document.querySelector('ego-pm').addEventListener('prediction', (e) => res(e.detail), { once: true })));
  await page.click('#run');
  r = await done;
  assert.equal(r.ood?.flagged, false, JSON.stringify(r.ood));
  assert.ok(!(await warning.isVisible()));
  assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
  await ctx.close();
});

test('the gallery holds both domains; an ego-hand example with two hands sends both hands\' boxes and draws two tracks', async () => {
  const { ctx, page, errors } = await open('/index.html?renderer=2d');
  const examples = JSON.parse(await fs.readFile(path.join(EX, 'examples.json'), 'utf8')).examples;
  for (const domain of ['metaworld', 'ego-hand']) {
    const want = examples.filter((/** @type {any} */ e) => e.domain === domain).map((/** @type {any} */ e) => e.id);
    assert.ok(want.length >= 8, `${domain}: ${want.length} examples`);
    const got = await page.locator(`#gallery .domain[data-domain="${domain}"] button`).evaluateAll((bs) => bs.map((b) => b.dataset.example));
    assert.deepEqual(got, want, `the ${domain} row of the gallery`);
  }
  const two = examples.find((/** @type {any} */ e) => e.domain === 'ego-hand' && e.hands[0].length === 2 && e.hands[1].length === 2);
  assert.ok(two, 'an ego-hand example with two hands in both input frames');
  const done = collect(page);
  await page.click(`#gallery button[data-example="${two.id}"]`);
  const r = await done;
  checkPrediction(r);
  const seen = await page.evaluate(() => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const { data } = m.viewer.pixels();
    let orange = 0;
    for (let k = 0; k < data.length; k += 4) if (data[k] === 255 && data[k + 1] === 140 && data[k + 2] === 0) orange++;
    return { boxes: m.lastRequest.boxes, orange };
  });
  assert.deepEqual(seen.boxes, two.hands, 'both hands\' boxes of both input frames reach the model');
  assert.ok(seen.orange > 20, `the second hand's track is drawn (${seen.orange} px)`);
  // the warning says whether the shipped model's statistics know the hands' domain
  const manifest = JSON.parse(await fs.readFile(path.join(ROOT, 'assets/model.json'), 'utf8'));
  const ood = JSON.parse(await fs.readFile(path.join(ROOT, 'assets', manifest.files.ood.path), 'utf8'));
  const known = ood.domains.some((/** @type {any} */ d) => d.name === 'ego-hand');
  assert.equal(await page.locator('ego-pm .ood').isVisible(), !known,
    known ? 'the model knows the ego-hand domain: no warning' : 'a Meta-World-only model warns on the hands');
  console.log(`# two hands: ${two.id}, the second track ${seen.orange} px; predicted boxes a state: ${r.states.map((/** @type {any} */ s) => s.boxes.length)}`);
  await page.screenshot({ path: path.join(ART, 'demo-ego-two-hands.png'), fullPage: true });
  assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
  await ctx.close();
});

test('the viewer draws the same pixels with WebGPU, WebGL2 and a 2D canvas (the CPU raster of the same scene)', async () => {
  for (const renderer of ['webgpu', 'webgl2', '2d']) {
    const { ctx, page, errors } = await open(`/index.html?renderer=${renderer}`);
    const done = collect(page);
    await page.click('#gallery button[data-example="door-open"]');
    checkPrediction(await done);
    const [backend, failures] = await page.evaluate(async () => {
      const v = /** @type {any} */ (document.querySelector('ego-pm')).viewer;
      return [await v.ready, v.failures];
    });
    assert.equal(backend, renderer, `the ${renderer} renderer did not start: ${failures.join('; ')}`);
    const now = await page.evaluate(() => {
      const v = /** @type {any} */ (document.querySelector('ego-pm')).viewer;
      return { backend: v.backend, failures: [...v.failures] };
    });
    if (renderer === 'webgpu' && now.backend !== 'webgpu') {
      // this headless Chromium loses its WebGPU device at once ("Device was destroyed.", with no destroy() call):
      // the viewer must say so and draw with the next renderer, not stay "drawn with webgpu" over a blank canvas
      assert.ok(now.failures.some((f) => /webgpu.*lost/.test(f)), JSON.stringify(now));
      assert.match(await page.locator('ego-pm .timings').textContent(), new RegExp(`drawn with ${now.backend}`));
      console.log(`# viewer webgpu: the device was lost in this browser (${now.failures.join('; ')}); drew with ${now.backend}`);
      await ctx.close();
      continue;
    }
    assert.match(await page.locator('ego-pm .timings').textContent(), new RegExp(`drawn with ${renderer}`));
    if (renderer === 'webgpu') {
      // A WebGPU canvas reads back empty in this headless Chromium (screenshots and drawImage, even after a raw-JS
      // clear), and mapAsync fails there ("A valid external Instance reference no longer exists", raw JS too).
      // So: the same draw through the same device into a texture, checked by WebGPU's validation (an error
      // scope), and compared with the CPU raster wherever the browser can map the buffer.
      const d = await page.evaluate(async () => {
        const v = /** @type {any} */ (document.querySelector('ego-pm')).viewer;
        const want = v.pixels();
        let got;
        try {
          got = await v.gpuPixels();
        } catch (e) {
          if (/async map/.test(String(e.message))) return { unreadable: String(e.message) };
          throw e;
        }
        let max = 0, off = 0;
        for (let i = 0; i < want.data.length; i++) {
          const e = Math.abs(got.data[i] - want.data[i]);
          if (e > max) max = e;
          if (e > 1) off++;
        }
        return { max, off, bytes: want.data.length, same: got.width === want.width && got.height === want.height };
      });
      if (d.unreadable) {
        console.log(`# viewer webgpu: drew with no validation error; this browser cannot map buffers (${d.unreadable}), pixels not compared`);
      } else {
        assert.ok(d.same && d.off === 0, `webgpu: ${d.off} of ${d.bytes} bytes differ by more than 1 from the CPU raster (max ${d.max})`);
        console.log(`# viewer webgpu: the WebGPU draw matches the CPU raster (max difference ${d.max})`);
      }
    } else {
      // the canvas's pixels as the page shows them (a clip on whole pixels: the element box may sit at a fraction)
      const canvas = page.locator(`ego-pm canvas[data-renderer="${renderer}"]`);
      await canvas.scrollIntoViewIfNeeded();
      const bb = await canvas.boundingBox();
      const size = await page.evaluate(() => { const v = /** @type {any} */ (document.querySelector('ego-pm')).viewer; return [v.canvas.width, v.canvas.height]; });
      const shot = await page.screenshot({ clip: { x: Math.round(bb.x), y: Math.round(bb.y), width: size[0], height: size[1] } });
      await fs.writeFile(path.join(ART, `viewer-${renderer}.png`), shot);
      const diff = await page.evaluate(async (b64) => {
        const want = /** @type {any} */ (document.querySelector('ego-pm')).viewer.pixels();
        const png = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
        const bmp = await createImageBitmap(new Blob([png], { type: 'image/png' }));
        if (bmp.width !== want.width || bmp.height !== want.height) return { size: `${bmp.width}x${bmp.height}, want ${want.width}x${want.height}` };
        const g = /** @type {OffscreenCanvasRenderingContext2D} */ (new OffscreenCanvas(bmp.width, bmp.height).getContext('2d'));
        g.drawImage(bmp, 0, 0);
        const got = g.getImageData(0, 0, bmp.width, bmp.height).data;
        let max = 0, off = 0, first = -1;
        for (let i = 0; i < got.length; i++) {
          const d = Math.abs(got[i] - want.data[i]);
          if (d > max) max = d;
          if (d > 1) { off++; if (first < 0) first = i >> 2; }
        }
        return { max, off, first: first < 0 ? null : [first % bmp.width, Math.floor(first / bmp.width)], bytes: got.length };
      }, shot.toString('base64'));
      assert.equal(diff.size, undefined, diff.size);
      assert.equal(diff.off, 0, `${renderer}: ${diff.off} of ${diff.bytes} bytes on screen differ by more than 1 from the CPU raster (max ${diff.max}, first at ${diff.first})`);
      console.log(`# viewer ${renderer}: the page shows the CPU raster's pixels (max difference ${diff.max})`);
    }
    assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
    await ctx.close();
  }
});

test('embed snippet from web/embed.html works in another page; the weights come from the Cache API the second time', async () => {
  const { ctx, page, requests } = await open('/__host.html');
  const done = collect(page);
  await page.evaluate(async () => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const blob = (f) => fetch(`/assets/examples/${f}`).then((r) => r.blob());
    const frames = await Promise.all([blob('drawer-open-t0.png'), blob('drawer-open-t1.png')]);
    m.predict({ frames, prompt: 'open the drawer' }).catch(() => {});
  });
  checkPrediction(await done);
  // the widget's own controls (the `controls` attribute of the snippet)
  await page.setInputFiles('ego-pm input[name="prev"]', path.join(EX, 'reach-t0.png'));
  await page.setInputFiles('ego-pm input[name="last"]', path.join(EX, 'reach-t1.png'));
  await page.fill('ego-pm input[name="prompt"]', 'reach for the goal position');
  const viaControls = collect(page);
  await page.click('ego-pm button[name="run"]');
  checkPrediction(await viaControls);
  await page.screenshot({ path: path.join(ART, 'embed.png'), fullPage: true });
  // a reload loads from the cache: no second download of the weights
  const before = requests.filter((u) => u.endsWith('stage1.safetensors')).length;
  await page.reload();
  await modelLoaded(page);
  assert.equal(requests.filter((u) => u.endsWith('stage1.safetensors')).length, before, 'weights fetched again');
  assert.deepEqual(requests.filter((u) => !u.startsWith(server.origin + '/') && !u.startsWith('blob:')), []);
  await ctx.close();
});

test('first load fetches each wasm and model file once; a reload transfers no wasm or model bytes (HTTP revalidation, Cache API)', async () => {
  const ctx = await browser.newContext();
  /** @type {{url: string, status: number, bytes: Promise<number>, round: number}[]} */
  const log = [];
  let round = 0;
  ctx.on('response', (r) => log.push({ url: r.url(), status: r.status(), round,
    bytes: r.request().sizes().then((s) => s.responseBodySize).catch(() => 0) }));
  const page = await ctx.newPage();
  const loaded = () => modelLoaded(page);
  await page.goto(server.origin + '/index.html');
  await loaded();
  round = 1;
  await page.reload();
  await loaded();
  await page.waitForLoadState('networkidle');
  const rows = await Promise.all(log.map(async (r) => ({ ...r, bytes: await r.bytes })));
  const big = /\.(wasm|wasm\.gz|safetensors)$|tokenizer\.json$/;
  const first = rows.filter((r) => r.round === 0);
  const again = rows.filter((r) => r.round === 1);
  // each module and model file once (a small JS module both the page and the worker import is asked for by each)
  for (const u of new Set(first.filter((r) => big.test(r.url)).map((r) => r.url))) {
    assert.equal(first.filter((r) => r.url === u).length, 1, `${u} fetched more than once on the first load`);
  }
  // the modules compressed (web/cached.js inflates them): no uncompressed one is fetched
  const wasm = first.filter((r) => /\.wasm(\.gz)?$/.test(r.url));
  assert.deepEqual(wasm.map((r) => r.url.replace(/.*\/(pkg[^/]*\/)/, '$1')).sort(), ['pkg-relaxed/egopm_bg.wasm.gz', 'pkg-viewer/egopm_bg.wasm.gz'],
    `the viewer's and the worker's modules, compressed (Chromium has relaxed-simd: the worker's probe picks the build with fused multiply-add)`);
  const sum = (rs) => rs.reduce((s, r) => s + r.bytes, 0);
  const reloadBig = again.filter((r) => big.test(r.url));
  assert.deepEqual(reloadBig.filter((r) => r.status === 200 && r.bytes > 0).map((r) => `${r.url} ${r.status} ${r.bytes}`), [],
    'a reload downloaded wasm or model bytes again');
  const by = (rs, re) => sum(rs.filter((r) => re.test(r.url)));
  console.log(`# first load: ${first.length} requests, ${sum(first)} bytes (wasm ${by(first, /\.wasm(\.gz)?$/)}, weights ${by(first, /\.safetensors$/)}, ` +
    `JS ${by(first, /\.js$/)}); reload: ${again.length} requests, ${sum(again)} bytes ` +
    `(${again.filter((r) => r.status === 304).length} answered 304, weights from the Cache API: ${again.filter((r) => /safetensors/.test(r.url)).length} requests)`);
  assert.ok(sum(again) < 100_000, `a reload transferred ${sum(again)} bytes`);
  assert.ok(sum(first) <= 10_000_000, `the first load transferred ${sum(first)} bytes (more than 10 MB)`);
  // the first prediction with the weights cached: a reload, then an example clicked once the model is up;
  // times from the navigation's start (logged: timings are measured, not asserted)
  round = 2;
  await page.reload();
  const t = await page.evaluate(() => new Promise((res, rej) => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const go = () => {
      const loaded = performance.now();
      m.addEventListener('prediction', (e) => res({ loaded, predicted: performance.now(), timings: e.detail.timings_ms }), { once: true });
      m.addEventListener('error', (e) => rej(new Error(e.detail.message)), { once: true });
      const click = () => {
        const b = /** @type {HTMLButtonElement | null} */ (document.querySelector('#gallery button[data-example="push"]'));
        if (b) b.click(); else setTimeout(click, 5);
      };
      click();
    };
    if (m.loaded) go(); else m.addEventListener('load', go, { once: true });
  }));
  console.log(`# first prediction with cached weights: ${t.predicted.toFixed(0)} ms after the reload's navigation began ` +
    `(the model loaded at ${t.loaded.toFixed(0)} ms; input ${(t.timings.input / 2).toFixed(1)} ms a frame, whole prediction ${t.timings.total.toFixed(1)} ms)`);
  await ctx.close();
});

test('a compressed module that does not match its glue (a stale .gz on the host) falls back to the plain module', async () => {
  const ctx = await browser.newContext();
  const wasm = [];
  ctx.on('request', (r) => /\.wasm(\.gz)?$/.test(r.url()) && wasm.push(new URL(r.url()).pathname));
  // the worker's compressed module replaced by the viewer's (a valid gzip of a valid module, the wrong one)
  const wrong = await fs.readFile(path.join(ROOT, 'pkg-viewer/egopm_bg.wasm.gz'));
  await ctx.route('**/pkg-relaxed/egopm_bg.wasm.gz', (r) => r.fulfill({ status: 200, body: wrong, headers: { 'content-type': 'application/octet-stream' } }));
  const page = await ctx.newPage();
  const errors = [];
  page.on('pageerror', (e) => errors.push(String(e)));
  await page.goto(server.origin + '/index.html');
  await modelLoaded(page);
  checkPrediction(await predictPush(page));
  assert.ok(wasm.includes('/pkg-relaxed/egopm_bg.wasm.gz') && wasm.includes('/pkg-relaxed/egopm_bg.wasm'),
    `the compressed module, then the plain one: ${JSON.stringify(wasm)}`);
  assert.deepEqual(errors, []);
  await ctx.close();
});

test('without Web Crypto (a page served over plain http) the worker checks the weights with the module\'s SHA-256', async () => {
  // an insecure context has crypto.getRandomValues (the module's random seeds) but no crypto.subtle
  const NO_CRYPTO = 'Object.defineProperty(self.crypto, "subtle", { value: undefined, configurable: true });\n';
  const context = async (damage) => {
    const ctx = await browser.newContext();
    await ctx.route('**/web/worker.js', async (r) => {
      const res = await r.fetch();
      await r.fulfill({ response: res, body: NO_CRYPTO + (await res.text()), headers: { ...res.headers(), 'cache-control': 'no-store' } });
    });
    if (damage) {
      await ctx.route('**/student/stage1.safetensors', async (r) => {
        const body = Buffer.from(await (await r.fetch()).body());
        body[body.length - 1] ^= 1;
        await r.fulfill({ status: 200, body, headers: { 'content-type': 'application/octet-stream' } });
      });
    }
    return ctx;
  };
  let ctx = await context(false);
  let page = await ctx.newPage();
  await page.goto(server.origin + '/index.html');
  await modelLoaded(page);
  const workers = page.workers();
  assert.equal(workers.length, 1);
  assert.equal(await workers[0].evaluate(() => self.crypto.subtle === undefined && typeof self.crypto.getRandomValues), 'function',
    'the worker has no Web Crypto digest');
  checkPrediction(await predictPush(page));
  await ctx.close();
  // and a damaged file is still refused by its hash
  ctx = await context(true);
  page = await ctx.newPage();
  await page.goto(server.origin + '/index.html');
  await assert.rejects(modelLoaded(page), /does not match the manifest/);
  await ctx.close();
});

test('a browser without relaxed SIMD gets the plain simd128 build and the same prediction', async () => {
  // This Chromium's V8 has relaxed SIMD on whatever its flags say (156: --no-experimental-wasm-relaxed-simd and
  // --no-wasm-relaxed-simd leave WebAssembly.validate accepting it), so such a browser is emulated: in the worker,
  // WebAssembly.validate refuses any module with a relaxed-SIMD opcode (0xfd, then 0x100-0x113 as LEB128) and the
  // relaxed build is unreachable, so a worker that picked it anyway would fail to load.
  const SHIM = `{ const validate = WebAssembly.validate;
    WebAssembly.validate = (b) => { const u = new Uint8Array(b.buffer ?? b, b.byteOffset ?? 0, b.byteLength);
      for (let i = 0; i + 2 < u.length; i++) if (u[i] === 0xfd && u[i + 1] >= 0x80 && u[i + 1] <= 0x93 && u[i + 2] === 0x02) return false;
      return validate(u); }; }\n`;
  const plain = {
    newContext: async () => {
      const ctx = await browser.newContext();
      await ctx.route('**/pkg-relaxed/**', (r) => r.fulfill({ status: 404, body: 'no relaxed SIMD here' }));
      await ctx.route('**/web/worker.js', async (r) => {
        const res = await r.fetch();
        await r.fulfill({ response: res, body: SHIM + (await res.text()), headers: { ...res.headers(), 'cache-control': 'no-store' } });
      });
      return ctx;
    },
  };
  const run = async (b) => {
    const ctx = await b.newContext();
    const wasm = [];
    ctx.on('request', (r) => /\.wasm(\.gz)?$/.test(r.url()) && wasm.push(new URL(r.url()).pathname));
    const page = await ctx.newPage();
    const errors = [];
    page.on('pageerror', (e) => errors.push(String(e)));
    await page.goto(server.origin + '/index.html');
    await page.setInputFiles('#file0', path.join(EX, 'push-t0.png'));
    await page.setInputFiles('#file1', path.join(EX, 'push-t1.png'));
    await page.fill('#prompt', 'push the puck to the goal');
    await modelLoaded(page);
    const done = collect(page);
    await page.click('#run');
    const r = await done;
    await ctx.close();
    return { r, wasm, errors };
  };
  const a = await run(plain);
  const b = await run(browser);
  assert.deepEqual(a.errors, []);
  assert.ok(a.wasm.includes('/pkg/egopm_bg.wasm.gz') && !a.wasm.some((u) => u.includes('pkg-relaxed')),
    `without relaxed-simd the worker loads pkg/: ${JSON.stringify(a.wasm)}`);
  assert.ok(b.wasm.includes('/pkg-relaxed/egopm_bg.wasm.gz'), `with it, pkg-relaxed/: ${JSON.stringify(b.wasm)}`);
  checkPrediction(a.r);
  // fused and unfused multiply-add round differently: the same narration, boxes within a pixel's width
  assert.deepEqual(a.r.states.map((s) => s.narration), b.r.states.map((s) => s.narration));
  for (let i = 0; i < 2; i++) {
    const d = Math.max(...a.r.states[i].boxes.flat().map((v, k) => Math.abs(v - b.r.states[i].boxes.flat()[k])));
    assert.ok(d < 1 / 128, `t=${i + 2} boxes differ by ${d}`);
  }
  assert.equal(a.r.frames, b.r.frames);
});

test('the widget never gets stuck: bad options refused by name, unreadable messages settled, a failed load reported at once', async () => {
  const { ctx, page, errors } = await open('/__host.html');
  const outcome = await page.evaluate(async () => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const blob = (f) => fetch(`/assets/examples/${f}`).then((r) => r.blob());
    const frames = await Promise.all([blob('reach-t0.png'), blob('reach-t1.png')]);
    const input = { frames, prompt: 'reach for the goal position' };
    const settle = (p) => Promise.race([p.then(() => 'resolved', (e) => `${e.kind}: ${e.message}`),
      new Promise((r) => setTimeout(() => r('hung'), 20000))]);
    const out = {};
    // 1. options the worker would refuse are refused before posting, each by name
    for (const [name, v] of [['-1', -1], ['2.5', 2.5], ['NaN', NaN]]) out[`steps ${name}`] = await settle(m.predict({ ...input, steps: v }));
    out['three boxes'] = await settle(m.predict({ ...input, boxes: [[[0, 0, 0.1, 0.1]], [[0, 0, 0.1, 0.1]], []] }));
    for (const v of ['abc', '1.5']) {
      m.setAttribute('steps', v);
      out[`steps="${v}"`] = await settle(m.predict(input));
    }
    m.removeAttribute('steps');
    out.status = m.ui.status.textContent;
    // 2. a message the worker cannot read settles the run it was for: with its id, and without one
    const post = m.worker.postMessage.bind(m.worker);
    m.worker.postMessage = (msg, t) => post({ ...msg, steps: 'abc' }, t);
    out['unreadable, with id'] = await settle(m.predict(input));
    m.worker.postMessage = (msg, t) => { const { id, ...rest } = msg; post({ ...rest, steps: 'abc' }, t); };
    out['unreadable, no id'] = await settle(m.predict(input));
    m.worker.postMessage = post;
    out.after = await settle(m.predict(input));
    // 3. a model that does not load: Run says so at once and keeps saying it; another model loads
    const failed = new Promise((r) => m.addEventListener('error', (e) => r(e.detail.kind), { once: true }));
    m.setAttribute('model', '/__bad/model.json');
    out['load error'] = await failed;
    out['run after a failed load'] = await settle(m.predict(input));
    out['message after'] = m.ui.message.textContent;
    out['status after'] = m.ui.status.textContent;
    const loaded = new Promise((r) => m.addEventListener('load', () => r('loaded'), { once: true }));
    m.setAttribute('model', '/assets/model.json');
    out.reloaded = await loaded;
    out['run after reload'] = await settle(m.predict(input));
    return out;
  });
  for (const k of ['steps -1', 'steps 2.5', 'steps NaN', 'steps="abc"', 'steps="1.5"']) {
    assert.match(outcome[k], /^input: steps must be a whole number/, `${k}: ${outcome[k]}`);
  }
  assert.match(outcome['three boxes'], /^input: boxes/);
  assert.match(outcome.status, /stopped: input error/, 'the status does not stay "predicting…"');
  assert.match(outcome['unreadable, with id'], /^protocol: /);
  assert.match(outcome['unreadable, no id'], /^protocol: /);
  assert.equal(outcome.after, 'resolved', 'a normal prediction after the unreadable ones');
  assert.equal(outcome['load error'], 'load');
  assert.match(outcome['run after a failed load'], /^load: the model did not load: .*SHA-256/);
  assert.match(outcome['message after'], /did not load/, 'the load error stays on screen');
  assert.match(outcome['status after'], /did not load/);
  assert.equal(outcome.reloaded, 'loaded');
  assert.equal(outcome['run after reload'], 'resolved');
  assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
  await ctx.close();
});

test('renderer faults: a WebGPU device lost right after configure and a lost WebGL2 context fall back with the same scene', async () => {
  // every WebGPU device is destroyed as soon as its canvas is configured
  const { ctx, page } = await open('/__host.html', () => {
    if (typeof GPUCanvasContext === 'undefined') return;
    const configure = GPUCanvasContext.prototype.configure;
    GPUCanvasContext.prototype.configure = function (cfg) {
      configure.call(this, cfg);
      cfg.device.destroy();
    };
  });
  const r = await page.evaluate(async () => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const blob = (f) => fetch(`/assets/examples/${f}`).then((x) => x.blob());
    const frames = await Promise.all([blob('reach-t0.png'), blob('reach-t1.png')]);
    const p = await m.predict({ frames, prompt: 'reach for the goal position' });
    const until = Date.now() + 10000; // the loss is reported asynchronously
    while (m.viewer.backend === 'webgpu' && Date.now() < until) await new Promise((res) => setTimeout(res, 100));
    await m.viewer.ready;
    const out = { hadGpu: 'gpu' in navigator, backend: m.viewer.backend, failures: [...m.viewer.failures], states: p.states.length };
    // then the WebGL2 context is lost: on to the 2D canvas, the scene kept
    if (m.viewer.backend === 'webgl2') {
      const before = m.viewer.pixels();
      m.viewer.canvas.getContext('webgl2').getExtension('WEBGL_lose_context').loseContext();
      const until2 = Date.now() + 10000;
      while (m.viewer.backend !== '2d' && Date.now() < until2) await new Promise((res) => setTimeout(res, 100));
      const g = m.viewer.canvas.getContext('2d');
      const shown = g.getImageData(0, 0, m.viewer.canvas.width, m.viewer.canvas.height).data;
      out.after = { backend: m.viewer.backend, failures: [...m.viewer.failures],
                    same: shown.length === before.data.length && shown.every((v, i) => v === before.data[i]) };
    }
    return out;
  });
  assert.equal(r.states, 2);
  if (r.hadGpu) {
    assert.notEqual(r.backend, 'webgpu', `still "drawn with webgpu" after the device was lost: ${JSON.stringify(r)}`);
    assert.ok(r.failures.some((f) => /webgpu.*lost/.test(f)), JSON.stringify(r.failures));
  }
  if (r.after) {
    assert.equal(r.after.backend, '2d', JSON.stringify(r.after));
    assert.ok(r.after.failures.some((f) => /webgl2.*lost/.test(f)), JSON.stringify(r.after.failures));
    assert.ok(r.after.same, 'the 2D canvas shows the scene the lost renderer showed');
  }
  await page.screenshot({ path: path.join(ART, 'renderer-fallback.png'), fullPage: true });
  await ctx.close();
});

test('the demo and the embed work under a strict Content-Security-Policy (no eval, no inline script, only this origin)', async () => {
  const csp = "default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; worker-src 'self'; connect-src 'self'; img-src 'self' blob: data:";
  const strict = await serve(ROOT, {}, { 'content-security-policy': csp });
  try {
    for (const url of ['/index.html', '/web/embed.html']) {
      const ctx = await browser.newContext({ viewport: { width: 1000, height: 1100 } });
      await ctx.addInitScript(() => {
        window.__violations = [];
        document.addEventListener('securitypolicyviolation', (e) => window.__violations.push(`${e.violatedDirective}: ${e.blockedURI}`));
      });
      const page = await ctx.newPage();
      const errors = [];
      page.on('pageerror', (e) => errors.push(String(e)));
      await page.goto(strict.origin + url);
      const r = await page.evaluate(async () => {
        const m = /** @type {any} */ (document.querySelector('ego-pm'));
        await new Promise((res, rej) => {
          if (m.loaded) return res(undefined);
          m.addEventListener('load', res, { once: true });
          m.addEventListener('error', (e) => rej(new Error(e.detail.message)), { once: true });
        });
        const blob = (f) => fetch(`/assets/examples/${f}`).then((x) => x.blob());
        const frames = await Promise.all([blob('push-t0.png'), blob('push-t1.png')]);
        const p = await m.predict({ frames, prompt: 'push the puck to the goal' });
        const violations = [...window.__violations];
        // the policy is in force: an inline script is blocked (and reported)
        const s = document.createElement('script');
        s.textContent = 'window.__inline = true';
        document.body.append(s);
        await new Promise((res) => setTimeout(res, 200));
        return { states: p.states.length, frames: !!p.frames, violations, enforced: !window.__inline && window.__violations.length > 0 };
      });
      assert.ok(r.enforced, `${url}: the policy was not in force`);
      assert.equal(r.states, 2, url);
      assert.ok(r.frames, `${url}: no frames drawn`);
      assert.deepEqual(r.violations, [], `${url}: the policy blocked something`);
      assert.deepEqual(errors, [], url);
      await ctx.close();
    }
  } finally {
    await strict.close();
  }
});

/** Resident memory (kB) of this browser's renderer processes (the page and its worker live there). */
async function rendererRss() {
  const root = browser.process?.()?.pid;
  let total = 0;
  for (const pid of await fs.readdir('/proc').catch(() => [])) {
    if (!/^\d+$/.test(pid)) continue;
    const cmd = await fs.readFile(`/proc/${pid}/cmdline`, 'utf8').catch(() => '');
    if (!cmd.includes('--type=renderer')) continue;
    if (root) {
      const st = await fs.readFile(`/proc/${pid}/status`, 'utf8').catch(() => '');
      let ppid = Number(/PPid:\s+(\d+)/.exec(st)?.[1]);
      let ours = false;
      for (let k = 0; k < 5 && ppid > 1; k++) {
        if (ppid === root) { ours = true; break; }
        const up = await fs.readFile(`/proc/${ppid}/status`, 'utf8').catch(() => '');
        ppid = Number(/PPid:\s+(\d+)/.exec(up)?.[1]);
      }
      if (!ours) continue;
    }
    const st = await fs.readFile(`/proc/${pid}/status`, 'utf8').catch(() => '');
    total += Number(/VmRSS:\s+(\d+)/.exec(st)?.[1] ?? 0);
  }
  return total;
}

test('soak: 200 predictions keep the JS heap, the wasm memory and the renderer flat; a storm of clicks and bad calls leaves it working', async () => {
  const { ctx, page, errors } = await open('/__host.html');
  const cdp = await ctx.newCDPSession(page);
  await page.evaluate(async () => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    const blob = (f) => fetch(`/assets/examples/${f}`).then((x) => x.blob());
    window.__input = { frames: await Promise.all([blob('push-t0.png'), blob('push-t1.png')]), prompt: 'push the puck to the goal' };
    window.__m = m;
  });
  const marks = [1, 50, 100, 200];
  const rows = [];
  let done = 0;
  for (const k of marks) {
    const wasm = await page.evaluate(async (n) => {
      let last = null;
      for (let i = 0; i < n; i++) last = await window.__m.predict({ ...window.__input, seed: i });
      return last.memory_bytes;
    }, k - done);
    done = k;
    await cdp.send('HeapProfiler.collectGarbage');
    const heap = (await cdp.send('Runtime.getHeapUsage')).usedSize;
    rows.push({ predictions: k, jsHeapMB: heap / 1e6, wasmMB: wasm / 1e6, rendererMB: (await rendererRss()) / 1e3 });
  }
  console.log(`# soak ${JSON.stringify(rows)}`);
  const flat = (key, tol) => {
    const v = rows.slice(1).map((r) => r[key]); // from the 50th on (the first prediction allocates what the rest reuse)
    assert.ok(Math.max(...v) <= Math.min(...v) * (1 + tol), `${key} grew: ${JSON.stringify(rows)}`);
  };
  flat('jsHeapMB', 0.10);
  flat('wasmMB', 0.10);
  flat('rendererMB', 0.10);
  assert.ok(rows[0].wasmMB > 0, 'the prediction reports the wasm memory');
  // the storm: Run / Cancel / Try again / Futures clicks and malformed calls, interleaved, without waiting
  const storm = await page.evaluate(async () => {
    const m = window.__m;
    const calls = [];
    const rnd = (() => { let x = 7; return () => (x = (x * 1103515245 + 12345) % 2147483648) / 2147483648; })();
    const bad = [{ steps: -3 }, { seed: 'x' }, { boxes: [[]] }, { prompt: '' }, { frames: [] }, { guidance: [99, 1] }, null];
    for (let i = 0; i < 60; i++) {
      const r = rnd();
      if (r < 0.3) calls.push(m.predict(window.__input).then(() => 'ok', (e) => e.kind));
      else if (r < 0.45) m.cancel();
      else if (r < 0.6) m.tryAgain();
      else if (r < 0.7) calls.push(m.futures(2).then(() => 'ok', (e) => e.kind));
      else calls.push(m.predict(bad[i % bad.length] === null ? null : { ...window.__input, ...bad[i % bad.length] }).then(() => 'ok', (e) => e.kind));
      if (rnd() < 0.3) await new Promise((res) => setTimeout(res, 5));
    }
    const outcomes = await Promise.race([Promise.all(calls), new Promise((res) => setTimeout(() => res('hung'), 60000))]);
    // whatever the storm left running settles; then a normal prediction works
    const until = Date.now() + 30000;
    while (m.running && Date.now() < until) await new Promise((res) => setTimeout(res, 50));
    const after = await m.predict(window.__input).then((p) => p.states.length, (e) => `${e.kind}: ${e.message}`);
    return { outcomes, after };
  });
  assert.notEqual(storm.outcomes, 'hung', 'a call of the storm never settled');
  const kinds = new Set(storm.outcomes);
  assert.ok([...kinds].every((k) => ['ok', 'busy', 'input', 'cancelled'].includes(k)), JSON.stringify([...kinds]));
  assert.equal(storm.after, 2, `a prediction after the storm: ${storm.after}`);
  assert.deepEqual(errors.filter((e) => !/Failed to load resource/.test(e)), []);
  await ctx.close();
});
