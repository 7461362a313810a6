// @ts-check
// The model's Web Worker: fetches, caches and checks the model files, then
// runs predictions one unit of work at a time (Stage I, one denoising step,
// one decode), yielding to the message loop between units so `cancel` gets
// through. Messages: web/protocol.js.
/// <reference lib="webworker" />
import init, { Session, sha256Hex } from '../pkg/egopm.js';
import { initModule } from './cached.js';

const CACHE = 'egopm-models-v1';
// The model's module in two builds of the same code (one JS glue): pkg-relaxed/ uses relaxed-simd's fused
// multiply-add, pkg/ plain simd128 for browsers without it. The probe is a module of one
// i8x16.relaxed_swizzle, which validates only where relaxed-simd is there.
const RELAXED = WebAssembly.validate(new Uint8Array([0, 97, 115, 109, 1, 0, 0, 0, 1, 5, 1, 96, 0, 1, 123, 3, 2, 1, 0, 10,
  15, 1, 13, 0, 65, 1, 253, 15, 65, 2, 253, 15, 253, 128, 2, 11]));
const WASM = RELAXED ? '../pkg-relaxed/egopm_bg.wasm' : '../pkg/egopm_bg.wasm';
const ready = initModule(init, new URL(WASM, import.meta.url));
/** @type {Session | null} */
let session = null;
let pumping = false;

/** @param {import('./protocol.js').Response} msg */
function post(msg) {
  /** @type {Transferable[]} */
  const transfer = [];
  if (msg.type === 'step') transfer.push(msg.rgba.buffer);
  if (msg.type === 'prediction' && msg.frames) transfer.push(...msg.frames.map((f) => f.buffer));
  self.postMessage(msg, transfer);
}

/** @param {string} kind @param {string} message @param {number | null} [id] */
function fail(kind, message, id = null) {
  post(/** @type {any} */ ({ type: 'error', id, kind, message }));
}

self.onmessage = async (e) => {
  const msg = e.data;
  try {
    await ready;
  } catch (err) {
    return fail('load', `the WebAssembly module did not start: ${err}`);
  }
  session ??= new Session();
  if (msg && msg.type === 'load') return load(msg.manifest);
  for (const r of session.handle(msg)) post(r);
  if (session.busy()) pump();
};

// Yields to the worker's event loop between two units of work, so that a `cancel` gets in: a message to
// itself through a MessageChannel, which (unlike a chain of setTimeout(0), clamped to 4 ms after five) costs
// no wait; the page's messages queue beside it and are handled in turn.
const yielder = new MessageChannel();
/** @type {(() => void)[]} */
const yielded = [];
yielder.port1.onmessage = () => yielded.shift()?.();
const yieldNow = () => new Promise((r) => { yielded.push(() => r(undefined)); yielder.port2.postMessage(null); });

async function pump() {
  if (pumping || !session) return;
  pumping = true;
  try {
    while (session.busy()) {
      for (const r of session.next()) post(r);
      await yieldNow(); // let a `cancel` in
    }
  } finally {
    pumping = false;
  }
}

/** @param {Response} res @param {(n: number) => void} onBytes */
async function readAll(res, onBytes) {
  if (!res.body) return new Uint8Array(await res.arrayBuffer());
  const reader = res.body.getReader();
  const chunks = [];
  let n = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    chunks.push(value);
    n += value.length;
    onBytes(n);
  }
  const out = new Uint8Array(n);
  let o = 0;
  for (const c of chunks) {
    out.set(c, o);
    o += c.length;
  }
  return out;
}

/** The SHA-256 of `b` in hex: the browser's own (Web Crypto, in secure contexts), else the module's. @param {Uint8Array} b */
async function sha256(b) {
  if (self.crypto?.subtle) {
    try {
      const d = new Uint8Array(await self.crypto.subtle.digest('SHA-256', b));
      return Array.from(d, (x) => x.toString(16).padStart(2, '0')).join('');
    } catch {
      // the module's below
    }
  }
  return sha256Hex(b);
}

/** @param {string} manifestUrl */
async function load(manifestUrl) {
  if (!session) return;
  try {
    const base = new URL(manifestUrl, self.location.href);
    const res = await fetch(base);
    if (!res.ok) throw new Error(`${base}: HTTP ${res.status}; is the model manifest there?`);
    const manifest = await res.json();
    if (manifest.format !== 'egopm-model' || manifest.version !== 1) {
      throw new Error(`${base}: not an egopm model manifest of version 1`);
    }
    const names = ['stage1', 'tokenizer', 'stage2', 'ood'].filter((n) => manifest.files[n]);
    if (!names.includes('stage1') || !names.includes('tokenizer')) throw new Error(`${base}: the manifest lists no stage1 or tokenizer`);
    const total = names.reduce((s, n) => s + manifest.files[n].bytes, 0);
    const cache = self.caches ? await self.caches.open(CACHE).catch(() => null) : null;
    /** @type {Record<string, Uint8Array>} */
    const bytes = {};
    let done = 0;
    for (const name of names) {
      const f = manifest.files[name];
      const url = new URL(f.path, base);
      const key = `${url.href}?sha256=${f.sha256}`;
      let b = null;
      const hit = cache && (await cache.match(key));
      if (hit) {
        b = new Uint8Array(await hit.arrayBuffer());
        if ((await sha256(b)) !== f.sha256) {
          await cache?.delete(key);
          b = null;
        }
      }
      if (!b) {
        const r = await fetch(url);
        if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
        b = await readAll(r, (n) => post({ type: 'progress', phase: 'download', loaded: done + n, total, file: f.path }));
        const sha = await sha256(b);
        if (sha !== f.sha256) {
          throw new Error(`${f.path}: SHA-256 ${sha.slice(0, 16)}… does not match the manifest's ${f.sha256.slice(0, 16)}…; the file is damaged or from another version`);
        }
        await cache?.put(key, new Response(b.slice(), { headers: { 'content-type': 'application/octet-stream' } })).catch(() => {});
      }
      done += f.bytes;
      post({ type: 'progress', phase: 'download', loaded: done, total, file: f.path });
      bytes[name] = b;
    }
    // every file was checked against the manifest above: the module does not hash them again
    const sha = (/** @type {string} */ n) => (manifest.files[n] ? manifest.files[n].sha256 : undefined);
    const loaded = session.loadVerified(bytes.stage1, sha('stage1'), bytes.tokenizer, bytes.stage2, sha('stage2'));
    // the out-of-domain statistics before the `load` answer, so the first prediction is checked
    const failed = bytes.ood && loaded[0]?.type === 'load' ? session.loadOod(bytes.ood) : [];
    for (const r of failed.length ? failed : loaded) post(r);
  } catch (err) {
    fail('load', err instanceof Error ? err.message : String(err));
  }
}
