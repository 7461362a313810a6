//! Token-at-a-time causal decoding of the autoregressive model's blocks in
//! plain f32 loops: the narration is generated one token at a time (batch 1,
//! a single position), where candle's ops cost more in dispatch, allocation
//! and strided copies than in arithmetic. For the shipped student's 8
//! tokens and `<ACT>` these loops take 0.95 ms, about 1.4 ms less a frame (Stage I medians 12.1 → 10.7) than
//! candle's path (docs/RESULTS.md, "The narration a token at a time…"). The same weights as
//! [`crate::nn::Blocks`] (transposed once at load), the same math as
//! [`crate::nn::Block::forward_cached`]; `crate/tests/stage1.rs` checks the
//! token-at-a-time hidden states and logits against PyTorch's.
//!
//! The prefix (dozens of positions) still runs through candle, whose
//! matmuls are efficient there; its key/value cache is handed over with
//! [`TokenDecoder::cache_from`]. (Plain-loop attention over whole short
//! sequences was tried too: 25% faster than candle's for the causal
//! 63-position prefix, 47% slower for the vision encoder's 65 positions;
//! not kept.)

use candle_core::{Result, Tensor};
use candle_nn::{LayerNorm, Linear};

use crate::nn::{Block, KvCache, LN_EPS};

/// y = x W^T + b with W stored transposed (in, out), row-major.
#[derive(Debug, Clone)]
struct Dense {
    wt: Vec<f32>,
    b: Vec<f32>,
    d_in: usize,
    d_out: usize,
}

impl Dense {
    fn new(l: &Linear) -> Result<Self> {
        let (d_out, d_in) = l.weight().dims2()?;
        let wt = l.weight().t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let b = match l.bias() {
            Some(b) => b.to_vec1::<f32>()?,
            None => vec![0.0; d_out],
        };
        Ok(Dense { wt, b, d_in, d_out })
    }

    fn forward(&self, x: &[f32], out: &mut Vec<f32>) {
        out.clear();
        out.extend_from_slice(&self.b);
        gemv(x, &self.wt, out);
    }
}

/// `out += x · wt` for `wt` (x.len(), out.len()) row-major: rows of the
/// transposed weight scaled and added, which vectorizes over `out`.
fn gemv(x: &[f32], wt: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        unsafe { gemv_fma(x, wt, out) };
        return;
    }
    gemv_plain(x, wt, out)
}

fn gemv_plain(x: &[f32], wt: &[f32], out: &mut [f32]) {
    gemv_with(x, wt, out, |w, x, o| o + w * x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gemv_fma(x: &[f32], wt: &[f32], out: &mut [f32]) {
    gemv_with(x, wt, out, |w, x, o| w.mul_add(x, o))
}

/// The loop of [`gemv`], four rows at a time; `madd(w, x, o)` is
/// `o + w · x` (fused where the caller is compiled with FMA).
#[inline(always)]
fn gemv_with(x: &[f32], wt: &[f32], out: &mut [f32], madd: impl Fn(f32, f32, f32) -> f32) {
    let n = out.len();
    let mut rows = wt.chunks_exact(n);
    let mut xs = x.chunks_exact(4);
    for xk in &mut xs {
        let (Some(r0), Some(r1), Some(r2), Some(r3)) = (rows.next(), rows.next(), rows.next(), rows.next()) else { return };
        for j in 0..n {
            let a = madd(r0[j], xk[0], out[j]);
            let a = madd(r1[j], xk[1], a);
            let a = madd(r2[j], xk[2], a);
            out[j] = madd(r3[j], xk[3], a);
        }
    }
    for (&xk, r) in xs.remainder().iter().zip(rows) {
        for (o, w) in out.iter_mut().zip(r) {
            *o = madd(*w, xk, *o);
        }
    }
}

/// Dot product with eight independent sums, which vectorizes (a single
/// running float sum cannot be reordered, so it would not).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[derive(Debug, Clone)]
struct Norm {
    w: Vec<f32>,
    b: Vec<f32>,
}

impl Norm {
    fn new(ln: &LayerNorm) -> Result<Self> {
        let w = ln.weight().to_vec1::<f32>()?;
        let b = match ln.bias() {
            Some(b) => b.to_vec1::<f32>()?,
            None => vec![0.0; w.len()],
        };
        Ok(Norm { w, b })
    }

    fn forward(&self, x: &[f32], out: &mut Vec<f32>) {
        let n = x.len() as f32;
        let mean = x.iter().sum::<f32>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + LN_EPS as f32).sqrt();
        out.clear();
        out.extend(x.iter().zip(&self.w).zip(&self.b).map(|((v, w), b)| (v - mean) * inv * w + b));
    }
}

#[derive(Debug, Clone)]
struct Layer {
    ln1: Norm,
    qkv: Dense,
    out: Dense,
    ln2: Norm,
    fc1: Dense,
    fc2: Dense,
}

/// Keys and values of every position so far, one pair per block, each
/// position-major (`pos * width + head * head_dim + j`).
#[derive(Debug, Clone, Default)]
pub struct TokenCache {
    kv: Vec<(Vec<f32>, Vec<f32>)>,
}

/// The blocks, the final LayerNorm and the LM head, for one token at a time.
#[derive(Debug, Clone)]
pub struct TokenDecoder {
    layers: Vec<Layer>,
    ln_final: Norm,
    lm_head: Dense,
    width: usize,
    heads: usize,
}

/// Scratch buffers of one decoding step.
#[derive(Default)]
struct Scratch {
    h: Vec<f32>,
    qkv: Vec<f32>,
    y: Vec<f32>,
    o: Vec<f32>,
    m: Vec<f32>,
    att: Vec<f32>,
}

impl TokenDecoder {
    pub fn new(blocks: &[Block], ln_final: &LayerNorm, lm_head: &Linear, heads: usize) -> Result<Self> {
        let layers = blocks
            .iter()
            .map(|b| {
                let (ln1, qkv, out, ln2, fc1, fc2) = b.parts();
                Ok(Layer {
                    ln1: Norm::new(ln1)?,
                    qkv: Dense::new(qkv)?,
                    out: Dense::new(out)?,
                    ln2: Norm::new(ln2)?,
                    fc1: Dense::new(fc1)?,
                    fc2: Dense::new(fc2)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let lm_head = Dense::new(lm_head)?;
        let width = lm_head.d_in;
        if heads == 0 || width % heads != 0 || layers.iter().any(|l| l.qkv.d_out != 3 * width || l.qkv.d_in != width) {
            candle_core::bail!("the blocks do not have width {width} with {heads} heads");
        }
        Ok(TokenDecoder { layers, ln_final: Norm::new(ln_final)?, lm_head, width, heads })
    }

    /// The cache of a prefix run through candle ([`crate::nn::Blocks::forward_cached`], batch 1).
    pub fn cache_from(&self, caches: &[KvCache]) -> Result<TokenCache> {
        if caches.len() != self.layers.len() {
            candle_core::bail!("{} caches for {} blocks", caches.len(), self.layers.len());
        }
        let flat = |t: &Tensor| -> Result<Vec<f32>> {
            // (1, h, t, d) -> (t, h, d)
            t.squeeze(0)?.transpose(0, 1)?.contiguous()?.flatten_all()?.to_vec1::<f32>()
        };
        let kv = caches
            .iter()
            .map(|c| match c.tensors() {
                Some((k, v)) => Ok((flat(k)?, flat(v)?)),
                None => Ok((Vec::new(), Vec::new())),
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(TokenCache { kv })
    }

    /// One position's input embedding `x` (width) through every block,
    /// appending its keys and values to `cache`, then the final LayerNorm:
    /// the hidden state (width).
    pub fn feed(&self, x: &[f32], cache: &mut TokenCache) -> Result<Vec<f32>> {
        let (w, h) = (self.width, self.heads);
        let d = w / h;
        if x.len() != w || cache.kv.len() != self.layers.len() {
            candle_core::bail!("decoder input of {} for width {w}, or a cache of {} blocks", x.len(), cache.kv.len());
        }
        let scale = 1.0 / (d as f32).sqrt();
        let mut x = x.to_vec();
        let mut s = Scratch::default();
        for (l, (ks, vs)) in self.layers.iter().zip(cache.kv.iter_mut()) {
            l.ln1.forward(&x, &mut s.h);
            l.qkv.forward(&s.h, &mut s.qkv);
            ks.extend_from_slice(&s.qkv[w..2 * w]);
            vs.extend_from_slice(&s.qkv[2 * w..]);
            let n = ks.len() / w;
            s.y.clear();
            s.y.resize(w, 0.0);
            for head in 0..h {
                let q = &s.qkv[head * d..][..d];
                s.att.clear();
                s.att.extend((0..n).map(|p| {
                    let k = &ks[p * w + head * d..][..d];
                    dot(q, k) * scale
                }));
                let max = s.att.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut total = 0.0;
                for a in s.att.iter_mut() {
                    *a = (*a - max).exp();
                    total += *a;
                }
                let y = &mut s.y[head * d..][..d];
                for (p, a) in s.att.iter().enumerate() {
                    let v = &vs[p * w + head * d..][..d];
                    let a = a / total;
                    for (yj, vj) in y.iter_mut().zip(v) {
                        *yj += a * vj;
                    }
                }
            }
            l.out.forward(&s.y, &mut s.o);
            for (xi, oi) in x.iter_mut().zip(&s.o) {
                *xi += oi;
            }
            l.ln2.forward(&x, &mut s.h);
            l.fc1.forward(&s.h, &mut s.m);
            for v in s.m.iter_mut() {
                *v /= 1.0 + (-*v).exp(); // SiLU
            }
            l.fc2.forward(&s.m, &mut s.o);
            for (xi, oi) in x.iter_mut().zip(&s.o) {
                *xi += oi;
            }
        }
        let mut out = Vec::with_capacity(w);
        self.ln_final.forward(&x, &mut out);
        Ok(out)
    }

    /// The LM head's logits (vocab) of a hidden state (width).
    pub fn logits(&self, hidden: &[f32]) -> Result<Vec<f32>> {
        if hidden.len() != self.width {
            candle_core::bail!("hidden state of {} for width {}", hidden.len(), self.width);
        }
        let mut out = Vec::with_capacity(self.lm_head.d_out);
        self.lm_head.forward(hidden, &mut out);
        Ok(out)
    }
}
