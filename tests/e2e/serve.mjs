// A static file server for the browser tests: serves the repository root on
// 127.0.0.1 (a free port), plus optional extra routes. No dependencies.
// Files go out as a static host sends them: an ETag and `no-cache` (the
// browser may keep them but asks again each time), answered 304 with no
// body when the browser's copy is current.
import crypto from 'node:crypto';
import http from 'node:http';
import fs from 'node:fs/promises';
import path from 'node:path';

const TYPES = {
  '.html': 'text/html; charset=utf-8', '.js': 'text/javascript', '.mjs': 'text/javascript', '.css': 'text/css',
  '.json': 'application/json', '.wasm': 'application/wasm', '.png': 'image/png', '.jpg': 'image/jpeg',
  '.safetensors': 'application/octet-stream', '.ts': 'text/plain',
};

/**
 * @param {string} root
 * @param {Record<string, string>} [extra] path -> HTML served at it
 * @param {Record<string, string>} [headers] sent with every response (a Content-Security-Policy)
 * @returns {Promise<{origin: string, close: () => Promise<void>}>}
 */
export async function serve(root, extra = {}, headers = {}) {
  const server = http.createServer(async (req, res) => {
    const url = new URL(req.url ?? '/', 'http://x');
    for (const [k, v] of Object.entries(headers)) res.setHeader(k, v);
    if (extra[url.pathname] !== undefined) {
      res.writeHead(200, { 'content-type': 'text/html; charset=utf-8' });
      return res.end(extra[url.pathname]);
    }
    const file = path.join(root, decodeURIComponent(url.pathname));
    if (!file.startsWith(root)) return res.writeHead(403).end();
    try {
      const body = await fs.readFile(file.endsWith(path.sep) ? path.join(file, 'index.html') : file);
      const etag = `"${crypto.createHash('sha1').update(body).digest('hex')}"`;
      const common = { etag, 'cache-control': 'no-cache' };
      if (req.headers['if-none-match'] === etag) return res.writeHead(304, common).end();
      res.writeHead(200, { ...common, 'content-type': TYPES[path.extname(file)] ?? 'application/octet-stream' });
      res.end(body);
    } catch {
      res.writeHead(404).end('not found');
    }
  });
  await new Promise((r) => server.listen(0, '127.0.0.1', () => r(undefined)));
  const addr = /** @type {import('node:net').AddressInfo} */ (server.address());
  return { origin: `http://127.0.0.1:${addr.port}`, close: () => new Promise((r) => server.close(() => r())) };
}

/** Resolves once the page's <ego-pm> has loaded its model; rejects with its load error. @param {import('playwright-core').Page} page */
export function modelLoaded(page) {
  return page.evaluate(() => new Promise((res, rej) => {
    const m = /** @type {any} */ (document.querySelector('ego-pm'));
    if (m.loaded) return res(undefined);
    m.addEventListener('load', res, { once: true });
    m.addEventListener('error', (e) => rej(new Error(e.detail.message)), { once: true });
  }));
}
