// @ts-check
// The page's and the worker's wasm modules through the Cache API: a copy
// kept there is revalidated with the host (If-None-Match / If-Modified-Since)
// and used when the host answers 304, so a reload transfers no module bytes
// even where the browser's HTTP cache does not keep a file this large; a
// host without validators gets a plain fetch. Every failure falls back to
// the network.
//
// The build writes each module gzip-compressed beside itself (X.wasm.gz, a
// third of its size): `wasmFetch` fetches that and inflates it in the
// browser (DecompressionStream), so the download is small on any static
// host, whatever it compresses; the inflated module is what the cache keeps
// (under the .gz's validators), so a reload compiles it straight from the
// cache. Without DecompressionStream, or if the compressed copy is missing
// or damaged, it fetches X.wasm itself.

const CACHE = 'egopm-modules-v2';
// the copies an earlier version kept (the uncompressed modules), dropped once
self.caches?.delete('egopm-modules-v1').catch(() => {});

/**
 * `url` through the cache; `inflate` (optional) turns a fresh response's
 * body into the one to use and keep.
 * @param {URL} url @param {(res: Response) => Promise<Response>} [inflate] @returns {Promise<Response>}
 */
export async function cachedFetch(url, inflate) {
  const cache = self.caches ? await self.caches.open(CACHE).catch(() => null) : null;
  const hit = cache ? await cache.match(url.href).catch(() => undefined) : undefined;
  /** @type {Record<string, string>} */
  const headers = {};
  const etag = hit?.headers.get('etag');
  const modified = hit?.headers.get('last-modified');
  if (etag) headers['if-none-match'] = etag;
  else if (modified) headers['if-modified-since'] = modified;
  const fetched = await fetch(url, { headers });
  if (fetched.status === 304 && hit) return hit;
  const res = fetched.ok && inflate ? await inflate(fetched) : fetched;
  if (res.ok && cache && (res.headers.get('etag') || res.headers.get('last-modified'))) {
    await cache.put(url.href, res.clone()).catch(() => {});
  }
  return res;
}

/** A gzip-compressed module's response as the module, with the response's validators. @param {Response} res */
async function inflated(res) {
  let bytes = new Uint8Array(await res.arrayBuffer());
  // a host may have inflated it already (Content-Encoding: gzip on .gz files)
  if (bytes[0] === 0x1f && bytes[1] === 0x8b) {
    bytes = new Uint8Array(await new Response(new Blob([bytes]).stream().pipeThrough(new DecompressionStream('gzip'))).arrayBuffer());
  }
  if (!(bytes[0] === 0 && bytes[1] === 0x61 && bytes[2] === 0x73 && bytes[3] === 0x6d)) throw new Error('not a wasm module');
  /** @type {Record<string, string>} */
  const headers = { 'content-type': 'application/wasm' };
  for (const h of ['etag', 'last-modified']) {
    const v = res.headers.get(h);
    if (v) headers[h] = v;
  }
  return new Response(bytes, { headers });
}

/**
 * Instantiates a wasm-bindgen module (`init`, its glue's default export) from `url` (X.wasm, through
 * `wasmFetch`); if that fails (a cached or compressed copy that does not match the glue: a host that
 * answers 304 by an old Last-Modified, a stale X.wasm.gz), the cached copies are dropped and X.wasm
 * itself is fetched once more.
 * @param {(opts: {module_or_path: Promise<Response>}) => Promise<any>} init @param {URL} url
 */
export async function initModule(init, url) {
  try {
    return await init({ module_or_path: wasmFetch(url) });
  } catch {
    await self.caches?.delete(CACHE).catch(() => {});
    return init({ module_or_path: cachedFetch(url) });
  }
}

/** A wasm module (`url` names X.wasm) as a Response for WebAssembly.instantiateStreaming. @param {URL} url @returns {Promise<Response>} */
export async function wasmFetch(url) {
  if (typeof DecompressionStream === 'function') {
    try {
      const res = await cachedFetch(new URL(url.href + '.gz'), inflated);
      if (res.ok) return res;
    } catch {
      // fall through to the uncompressed module
    }
  }
  return cachedFetch(url);
}
