//! Multi-head attention over row-major buffers: the whole-sequence form
//! (packed products for the scores and the mix) and the one-query form that
//! token-at-a-time decoding runs against a cache.

use super::gemm::{gemm, Packed};
use super::math::{dot, softmax};

/// Rows of a head's queries, keys or values inside a wider row-major
/// buffer: row i at `data[i * ld + off..]`.
#[derive(Clone, Copy)]
pub struct Rows<'a> {
    pub data: &'a [f32],
    pub ld: usize,
    pub off: usize,
}

/// Multi-head attention of `m` queries over `n` keys and values, into `y`
/// (m, heads · d), head by head: scores Q Kᵀ / √d (packed products), a
/// softmax per row (over 0..=i with `causal`), then P V.
#[allow(clippy::too_many_arguments)]
pub fn attend(q: Rows, k: Rows, v: Rows, m: usize, n: usize, heads: usize, d: usize, causal: bool, att: &mut Vec<f32>,
          keys: &mut Option<Packed>, values: &mut Option<Packed>, y: &mut [f32]) {
    let w = heads * d;
    let scale = 1.0 / (d as f32).sqrt();
    att.resize(m * n, 0.0);
    let keys = keys.get_or_insert_with(|| Packed::new(0, 0, |_, _| 0.0));
    let values = values.get_or_insert_with(|| Packed::new(0, 0, |_, _| 0.0));
    for head in 0..heads {
        let (ko, vo) = (k.off + head * d, v.off + head * d);
        keys.refill(d, n, |kk, j| k.data[j * k.ld + ko + kk]);
        values.refill(n, d, |kk, j| v.data[kk * v.ld + vo + j]);
        gemm(&q.data[q.off + head * d..], q.ld, m, keys, None, att, n, false);
        for (i, row) in att.chunks_exact_mut(n).enumerate() {
            let seen = if causal { (i + 1).min(n) } else { n };
            row[..seen].iter_mut().for_each(|a| *a *= scale);
            softmax(&mut row[..seen]);
            row[seen..].iter_mut().for_each(|a| *a = 0.0);
        }
        gemm(att, n, m, values, None, &mut y[head * d..], w, false);
    }
}

/// One query `q` (heads · d) against `n` cached keys and values (each
/// position-major, `pos * heads · d + head * d + j`) -> `y` (heads · d),
/// zeroed first. `att` is scratch.
pub fn attend_cached(q: &[f32], keys: &[f32], values: &[f32], heads: usize, d: usize, att: &mut Vec<f32>, y: &mut Vec<f32>) {
    let w = heads * d;
    let n = keys.len() / w;
    let scale = 1.0 / (d as f32).sqrt();
    y.clear();
    y.resize(w, 0.0);
    for head in 0..heads {
        let qh = &q[head * d..][..d];
        att.clear();
        att.extend((0..n).map(|p| dot(qh, &keys[p * w + head * d..][..d]) * scale));
        softmax(att);
        let yh = &mut y[head * d..][..d];
        for (p, &a) in att.iter().enumerate() {
            for (yj, vj) in yh.iter_mut().zip(&values[p * w + head * d..][..d]) {
                *yj += a * vj;
            }
        }
    }
}

/// Multi-head attention of `nq` queries `q` (nq, heads · d) over `nkv`
/// keys and values interleaved in `kv` (nkv, 2 · heads · d: the keys, then
/// the values), where query r sees token j only if `allowed(r, j)`; a
/// query that sees none gets a zero row. -> `y` (nq, heads · d), which must
/// be zeroed. Exact softmax (libm's `exp`): a few queries, no hot loop.
#[allow(clippy::too_many_arguments)]
pub fn attend_masked(q: &[f32], kv: &[f32], nq: usize, nkv: usize, heads: usize, d: usize,
                     allowed: impl Fn(usize, usize) -> bool, att: &mut Vec<f32>, y: &mut [f32]) {
    let c = heads * d;
    let scale = 1.0 / (d as f32).sqrt();
    att.clear();
    att.resize(nkv, 0.0);
    for r in 0..nq {
        for head in 0..heads {
            let qr = &q[r * c + head * d..][..d];
            let mut max = f32::NEG_INFINITY;
            for (j, a) in att.iter_mut().enumerate() {
                *a = if allowed(r, j) {
                    let k = &kv[j * 2 * c + head * d..][..d];
                    qr.iter().zip(k).map(|(x, y)| x * y).sum::<f32>() * scale
                } else {
                    f32::NEG_INFINITY
                };
                max = max.max(*a);
            }
            if max == f32::NEG_INFINITY {
                continue;
            }
            let mut total = 0.0;
            for a in att.iter_mut() {
                *a = (*a - max).exp();
                total += *a;
            }
            let yr = &mut y[r * c + head * d..][..d];
            for (j, a) in att.iter().enumerate() {
                if *a > 0.0 {
                    let v = &kv[j * 2 * c + c + head * d..][..d];
                    let a = a / total;
                    yr.iter_mut().zip(v).for_each(|(o, v)| *o += a * v);
                }
            }
        }
    }
}
