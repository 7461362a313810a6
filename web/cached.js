// @ts-check
// The page's and the worker's wasm modules through the Cache API: a copy
// kept there is revalidated with the host (If-None-Match / If-Modified-Since)
// and used when the host answers 304, so a reload transfers no module bytes
// even where the browser's HTTP cache does not keep a file this large; a
// host without validators gets a plain fetch. Every failure falls back to
// the network.

const CACHE = 'egopm-modules-v1';

/** @param {URL} url @returns {Promise<Response>} */
export async function cachedFetch(url) {
  const cache = self.caches ? await self.caches.open(CACHE).catch(() => null) : null;
  const hit = cache ? await cache.match(url.href).catch(() => undefined) : undefined;
  /** @type {Record<string, string>} */
  const headers = {};
  const etag = hit?.headers.get('etag');
  const modified = hit?.headers.get('last-modified');
  if (etag) headers['if-none-match'] = etag;
  else if (modified) headers['if-modified-since'] = modified;
  const res = await fetch(url, { headers });
  if (res.status === 304 && hit) return hit;
  if (res.ok && cache && (res.headers.get('etag') || res.headers.get('last-modified'))) {
    await cache.put(url.href, res.clone()).catch(() => {});
  }
  return res;
}
