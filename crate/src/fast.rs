//! Plain f32 loops over row-major buffers for the ops where candle's cost
//! more in dispatch, allocation and strided copies than in arithmetic at
//! these sizes (tens of positions, widths of 24–192, one image): the pre-LN
//! transformer block ([`crate::nn::Block`]: Φ_V, ψ, the Stage I prefix, the
//! conditioner's self-attention, and through [`crate::decode::TokenDecoder`]
//! one narration token at a time), the UNet's transformer block
//! ([`CrossLayer`]), and the 3x3 convolution ([`conv3`], for
//! [`crate::nn::Conv3`]). All of it is one packed, register-tiled matrix
//! product ([`gemm`]: AVX2 and FMA picked at run time natively; plain loops
//! elsewhere, which the compiler vectorizes for wasm's `simd128`) and a few
//! passes over the rows, with a branch-free `exp` for SiLU and softmax.
//!
//! The same weights as the candle modules (packed once at load), the same
//! math to float rounding: `crate/tests/fast.rs`, `conv.rs` and `cca.rs`
//! compare every path with candle's reference on odd sizes, and the models'
//! parity tests compare the results with PyTorch. Measured in
//! docs/RESULTS.md ("The shorter prefix, the plain-loop kernels…").

use candle_core::{Result, Tensor};
use candle_nn::{LayerNorm, Linear};

use crate::nn::LN_EPS;

/// Columns of a packed panel (two AVX registers).
const NR: usize = 16;

/// B (k, n) of `C = A · B` packed as panels of 16 columns (`NR`), each (k, NR)
/// row-major and zero-padded past column n.
#[derive(Debug, Clone)]
pub struct Packed {
    p: Vec<f32>,
    k: usize,
    n: usize,
}

impl Packed {
    /// From `get(row, col)` of a (k, n) matrix.
    pub fn new(k: usize, n: usize, get: impl Fn(usize, usize) -> f32) -> Self {
        let mut p = Packed { p: Vec::new(), k: 0, n: 0 };
        p.refill(k, n, get);
        p
    }

    /// Refills a packed buffer in place (attention's keys and values, once a
    /// head), keeping its allocation.
    fn refill(&mut self, k: usize, n: usize, get: impl Fn(usize, usize) -> f32) {
        let panels = n.div_ceil(NR);
        self.p.clear();
        self.p.resize(panels * k * NR, 0.0);
        for pi in 0..panels {
            for kk in 0..k {
                let row = &mut self.p[(pi * k + kk) * NR..][..NR];
                for (j, v) in row.iter_mut().enumerate() {
                    let c = pi * NR + j;
                    if c < n {
                        *v = get(kk, c);
                    }
                }
            }
        }
        self.k = k;
        self.n = n;
    }
}

/// `C[i][j] (+)= Σ_k A[i][k] B[k][j] (+ bias[j])` for `m` rows of A (row
/// stride `lda`) and C (row stride `ldc`); with `add` the product is added
/// to C (a residual), else written.
#[allow(clippy::too_many_arguments)]
pub fn gemm(a: &[f32], lda: usize, m: usize, b: &Packed, bias: Option<&[f32]>, c: &mut [f32], ldc: usize, add: bool) {
    assert!(m == 0 || (a.len() >= (m - 1) * lda + b.k && c.len() >= (m - 1) * ldc + b.n), "gemm: buffers too small");
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features; the bounds are checked above and in the tiles.
        unsafe { gemm_avx2(a, lda, m, b, bias, c, ldc, add) };
        return;
    }
    gemm_plain(a, lda, m, b, bias, c, ldc, add)
}

/// Writes one tile's `mr` rows and `nc` columns into C.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn store<const MR: usize>(t: &[[f32; NR]; MR], mr: usize, i: usize, c0: usize, nc: usize, bias: Option<&[f32]>,
                          c: &mut [f32], ldc: usize, add: bool) {
    for (r, row) in t.iter().enumerate().take(mr) {
        let out = &mut c[(i + r) * ldc + c0..][..nc];
        for (j, o) in out.iter_mut().enumerate() {
            let v = row[j] + bias.map_or(0.0, |b| b[c0 + j]);
            *o = if add { *o + v } else { v };
        }
    }
}

#[inline(always)]
fn tile_plain<const MR: usize>(a: &[f32], lda: usize, panel: &[f32], k: usize) -> [[f32; NR]; MR] {
    let mut t = [[0f32; NR]; MR];
    for kk in 0..k {
        let b: &[f32; NR] = panel[kk * NR..][..NR].try_into().expect("a panel row");
        for (r, tr) in t.iter_mut().enumerate() {
            let av = a[r * lda + kk];
            for j in 0..NR {
                tr[j] += av * b[j];
            }
        }
    }
    t
}

#[allow(clippy::too_many_arguments)]
fn gemm_plain(a: &[f32], lda: usize, m: usize, b: &Packed, bias: Option<&[f32]>, c: &mut [f32], ldc: usize, add: bool) {
    const MR: usize = 4;
    let k = b.k;
    for pi in 0..b.n.div_ceil(NR) {
        let panel = &b.p[pi * k * NR..][..k * NR];
        let (c0, nc) = (pi * NR, NR.min(b.n - pi * NR));
        let mut i = 0;
        while i + MR <= m {
            store(&tile_plain::<MR>(&a[i * lda..], lda, panel, k), MR, i, c0, nc, bias, c, ldc, add);
            i += MR;
        }
        while i < m {
            store(&tile_plain::<1>(&a[i * lda..], lda, panel, k), 1, i, c0, nc, bias, c, ldc, add);
            i += 1;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const MR: usize>(a: &[f32], lda: usize, panel: &[f32], k: usize) -> [[f32; NR]; MR] {
    use std::arch::x86_64::*;
    assert!(a.len() >= (MR - 1) * lda + k && panel.len() >= k * NR);
    let (ap, bp) = (a.as_ptr(), panel.as_ptr());
    let mut c0 = [_mm256_setzero_ps(); MR];
    let mut c1 = [_mm256_setzero_ps(); MR];
    for kk in 0..k {
        // SAFETY: kk < k, r < MR: in bounds by the assert.
        let b0 = _mm256_loadu_ps(bp.add(kk * NR));
        let b1 = _mm256_loadu_ps(bp.add(kk * NR + 8));
        for r in 0..MR {
            let av = _mm256_set1_ps(*ap.add(r * lda + kk));
            c0[r] = _mm256_fmadd_ps(av, b0, c0[r]);
            c1[r] = _mm256_fmadd_ps(av, b1, c1[r]);
        }
    }
    let mut t = [[0f32; NR]; MR];
    for r in 0..MR {
        _mm256_storeu_ps(t[r].as_mut_ptr(), c0[r]);
        _mm256_storeu_ps(t[r].as_mut_ptr().add(8), c1[r]);
    }
    t
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx2(a: &[f32], lda: usize, m: usize, b: &Packed, bias: Option<&[f32]>, c: &mut [f32], ldc: usize, add: bool) {
    const MR: usize = 6;
    let k = b.k;
    for pi in 0..b.n.div_ceil(NR) {
        let panel = &b.p[pi * k * NR..][..k * NR];
        let (c0, nc) = (pi * NR, NR.min(b.n - pi * NR));
        let mut i = 0;
        while i + MR <= m {
            store(&tile_avx2::<MR>(&a[i * lda..], lda, panel, k), MR, i, c0, nc, bias, c, ldc, add);
            i += MR;
        }
        if i == m {
            continue;
        }
        let a = &a[i * lda..];
        match m - i {
            1 => store(&tile_avx2::<1>(a, lda, panel, k), 1, i, c0, nc, bias, c, ldc, add),
            2 => store(&tile_avx2::<2>(a, lda, panel, k), 2, i, c0, nc, bias, c, ldc, add),
            3 => store(&tile_avx2::<3>(a, lda, panel, k), 3, i, c0, nc, bias, c, ldc, add),
            4 => store(&tile_avx2::<4>(a, lda, panel, k), 4, i, c0, nc, bias, c, ldc, add),
            _ => store(&tile_avx2::<5>(a, lda, panel, k), 5, i, c0, nc, bias, c, ldc, add),
        }
    }
}

/// `y = x W^T + b` of a candle [`Linear`], W packed.
#[derive(Debug, Clone)]
pub struct Dense {
    w: Packed,
    b: Option<Vec<f32>>,
}

impl Dense {
    pub fn new(l: &Linear) -> Result<Self> {
        let (d_out, d_in) = l.weight().dims2()?;
        let w = l.weight().flatten_all()?.to_vec1::<f32>()?;
        let b = l.bias().map(|b| b.to_vec1::<f32>()).transpose()?;
        Ok(Dense { w: Packed::new(d_in, d_out, |kk, j| w[j * d_in + kk]), b })
    }

    pub fn d_in(&self) -> usize {
        self.w.k
    }

    pub fn d_out(&self) -> usize {
        self.w.n
    }

    /// `m` rows of `x` (m, d_in) -> `out` (m, d_out), or added to it with `add`.
    pub fn forward(&self, x: &[f32], m: usize, out: &mut [f32], add: bool) {
        gemm(x, self.w.k, m, &self.w, self.b.as_deref(), out, self.w.n, add)
    }
}

/// LayerNorm over the last dimension.
#[derive(Debug, Clone)]
pub struct Norm {
    w: Vec<f32>,
    b: Vec<f32>,
}

impl Norm {
    pub fn new(ln: &LayerNorm) -> Result<Self> {
        let w = ln.weight().to_vec1::<f32>()?;
        let b = match ln.bias() {
            Some(b) => b.to_vec1::<f32>()?,
            None => vec![0.0; w.len()],
        };
        Ok(Norm { w, b })
    }

    /// Every row of `x` (rows of `w.len()`) into `out`.
    pub fn forward(&self, x: &[f32], out: &mut Vec<f32>) {
        let c = self.w.len();
        out.clear();
        out.resize(x.len(), 0.0);
        for (xr, or) in x.chunks_exact(c).zip(out.chunks_exact_mut(c)) {
            let n = c as f32;
            let mean = xr.iter().sum::<f32>() / n;
            let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
            let inv = 1.0 / (var + LN_EPS as f32).sqrt();
            for (((o, v), w), b) in or.iter_mut().zip(xr).zip(&self.w).zip(&self.b) {
                *o = (v - mean) * inv * w + b;
            }
        }
    }
}

/// Scratch buffers of a block, kept between calls of one forward.
#[derive(Default)]
pub struct Scratch {
    h: Vec<f32>,
    qkv: Vec<f32>,
    kv: Vec<f32>,
    y: Vec<f32>,
    m: Vec<f32>,
    att: Vec<f32>,
    keys: Option<Packed>,
    values: Option<Packed>,
}

/// Rows of a head's queries, keys or values inside a wider row-major
/// buffer: row i at `data[i * ld + off..]`.
#[derive(Clone, Copy)]
struct Rows<'a> {
    data: &'a [f32],
    ld: usize,
    off: usize,
}

/// Multi-head attention of `m` queries over `n` keys and values, into `y`
/// (m, heads · d), head by head: scores Q Kᵀ / √d (packed products), a
/// softmax per row (over 0..=i with `causal`), then P V.
#[allow(clippy::too_many_arguments)]
fn attend(q: Rows, k: Rows, v: Rows, m: usize, n: usize, heads: usize, d: usize, causal: bool, att: &mut Vec<f32>,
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

/// One pre-LN block's weights (`ln1`, `attn.qkv`, `attn.out`, `ln2`,
/// `mlp.fc1`, `mlp.fc2`), for whole sequences and for one position at a time.
#[derive(Debug, Clone)]
pub struct Layer {
    ln1: Norm,
    qkv: Dense,
    out: Dense,
    ln2: Norm,
    fc1: Dense,
    fc2: Dense,
    heads: usize,
}

impl Layer {
    pub fn new(parts: (&LayerNorm, &Linear, &Linear, &LayerNorm, &Linear, &Linear), heads: usize) -> Result<Self> {
        let (ln1, qkv, out, ln2, fc1, fc2) = parts;
        let l = Layer {
            ln1: Norm::new(ln1)?,
            qkv: Dense::new(qkv)?,
            out: Dense::new(out)?,
            ln2: Norm::new(ln2)?,
            fc1: Dense::new(fc1)?,
            fc2: Dense::new(fc2)?,
            heads,
        };
        let w = l.width();
        if heads == 0 || w % heads != 0 || l.qkv.d_out() != 3 * w || l.out.d_in() != w || l.fc1.d_in() != w
            || l.fc2.d_in() != l.fc1.d_out() || l.fc2.d_out() != w
        {
            candle_core::bail!("a block of width {w} with {heads} heads has mismatched layers");
        }
        Ok(l)
    }

    pub fn width(&self) -> usize {
        self.qkv.d_in()
    }

    /// The block on `m` positions `x` (m, width), in place. With `causal`,
    /// position i sees 0..=i. `kv`: the keys and values of the positions are
    /// appended to it (position-major, `pos * width + head * head_dim + j`),
    /// for token-at-a-time decoding after the sequence.
    pub fn forward_seq(&self, x: &mut [f32], m: usize, causal: bool, s: &mut Scratch, kv: Option<&mut (Vec<f32>, Vec<f32>)>) {
        self.self_attention(x, m, causal, s, kv);
        self.feed_forward(x, m, s);
    }

    /// `x += out(Attn(ln1 x))` over `m` positions (see [`Layer::forward_seq`]).
    fn self_attention(&self, x: &mut [f32], m: usize, causal: bool, s: &mut Scratch, kv: Option<&mut (Vec<f32>, Vec<f32>)>) {
        let w = self.width();
        let (h, d) = (self.heads, w / self.heads);
        self.ln1.forward(x, &mut s.h);
        s.qkv.resize(m * 3 * w, 0.0);
        self.qkv.forward(&s.h, m, &mut s.qkv, false);
        if let Some((ks, vs)) = kv {
            for row in s.qkv.chunks_exact(3 * w) {
                ks.extend_from_slice(&row[w..2 * w]);
                vs.extend_from_slice(&row[2 * w..]);
            }
        }
        s.y.clear();
        s.y.resize(m * w, 0.0);
        let q = Rows { data: &s.qkv, ld: 3 * w, off: 0 };
        let k = Rows { data: &s.qkv, ld: 3 * w, off: w };
        let v = Rows { data: &s.qkv, ld: 3 * w, off: 2 * w };
        attend(q, k, v, m, m, h, d, causal, &mut s.att, &mut s.keys, &mut s.values, &mut s.y);
        self.out.forward(&s.y, m, x, true);
    }

    /// `x += fc2(SiLU(fc1(ln2 x)))` over `m` positions.
    fn feed_forward(&self, x: &mut [f32], m: usize, s: &mut Scratch) {
        self.ln2.forward(x, &mut s.h);
        s.m.resize(m * self.fc1.d_out(), 0.0);
        self.fc1.forward(&s.h, m, &mut s.m, false);
        silu(&mut s.m);
        self.fc2.forward(&s.m, m, x, true);
    }

    /// One position `x` (width) after the cached ones in `kv`, in place;
    /// appends its key and value (causal decoding).
    pub fn forward_token(&self, x: &mut [f32], s: &mut Scratch, kv: &mut (Vec<f32>, Vec<f32>)) {
        let w = self.width();
        let (h, d) = (self.heads, w / self.heads);
        let scale = 1.0 / (d as f32).sqrt();
        self.ln1.forward(x, &mut s.h);
        s.qkv.resize(3 * w, 0.0);
        self.qkv.forward(&s.h, 1, &mut s.qkv, false);
        let (ks, vs) = kv;
        ks.extend_from_slice(&s.qkv[w..2 * w]);
        vs.extend_from_slice(&s.qkv[2 * w..]);
        let n = ks.len() / w;
        s.y.clear();
        s.y.resize(w, 0.0);
        for head in 0..h {
            let q = &s.qkv[head * d..][..d];
            s.att.clear();
            s.att.extend((0..n).map(|p| dot(q, &ks[p * w + head * d..][..d]) * scale));
            softmax(&mut s.att);
            let y = &mut s.y[head * d..][..d];
            for (p, &a) in s.att.iter().enumerate() {
                for (yj, vj) in y.iter_mut().zip(&vs[p * w + head * d..][..d]) {
                    *yj += a * vj;
                }
            }
        }
        self.out.forward(&s.y, 1, x, true);
        self.feed_forward(x, 1, s);
    }
}

/// e^x to about 2 ulp (Cephes' `expf`: x = n ln 2 + r, |r| <= ln 2 / 2, a
/// degree-6 polynomial of r, times 2^n built in the exponent bits), with
/// no branches, so a loop over a slice vectorizes (libm's `expf` does not,
/// and the blocks' SiLU and softmax take hundreds of thousands of them).
/// Inputs below -87.3 give ~0 (not subnormals), above 88.7 give ~3.4e38.
#[inline(always)]
fn exp_approx(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting it rounds to an integer
    let x = x.clamp(-87.3, 88.7);
    let t = x * LOG2E + ROUND; // n in the low mantissa bits: bits(t) = bits(ROUND) + n
    let n = t - ROUND;
    let r = x - n * C1 - n * C2;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5; // Cephes: 5.0000001201e-1, which is 0.5 in f32
    let e = p * r * r + r + 1.0;
    // 2^n from the bits, without a float-to-int conversion (which would not vectorize)
    e * f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits() - 127) << 23)
}

#[inline(always)]
fn silu_with(v: &mut [f32]) {
    for x in v.iter_mut() {
        *x /= 1.0 + exp_approx(-*x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn silu_avx2(v: &mut [f32]) {
    silu_with(v)
}

/// SiLU in place: x · sigmoid(x).
pub fn silu(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features.
        unsafe { silu_avx2(v) };
        return;
    }
    silu_with(v)
}

/// Subtracts `max`, exponentiates and sums: softmax's numerators and their total.
#[inline(always)]
fn exp_sum_with(v: &mut [f32], max: f32) -> f32 {
    let mut acc = [0f32; 8];
    let mut chunks = v.chunks_exact_mut(8);
    for c in &mut chunks {
        for (a, x) in acc.iter_mut().zip(c.iter_mut()) {
            *x = exp_approx(*x - max);
            *a += *x;
        }
    }
    let mut total: f32 = 0.0;
    for x in chunks.into_remainder() {
        *x = exp_approx(*x - max);
        total += *x;
    }
    total + acc.iter().sum::<f32>()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_sum_avx2(v: &mut [f32], max: f32) -> f32 {
    exp_sum_with(v, max)
}

/// A row of scaled scores -> its softmax, in place.
fn softmax(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    #[cfg(target_arch = "x86_64")]
    let total = if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features.
        unsafe { exp_sum_avx2(row, max) }
    } else {
        exp_sum_with(row, max)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let total = exp_sum_with(row, max);
    let inv = 1.0 / total;
    row.iter_mut().for_each(|a| *a *= inv);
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

/// Layers applied to every sequence of a (b, t, c) f32 tensor.
pub fn forward_tensor(layers: &[&Layer], x: &Tensor, causal: bool) -> Result<Tensor> {
    let (b, t, c) = x.dims3()?;
    if layers.iter().any(|l| l.width() != c) {
        candle_core::bail!("blocks of width {} given a width of {c}", layers.first().map_or(0, |l| l.width()));
    }
    let mut v = x.flatten_all()?.to_vec1::<f32>()?;
    let mut s = Scratch::default();
    for seq in v.chunks_exact_mut(t * c) {
        for l in layers {
            l.forward_seq(seq, t, causal, &mut s, None);
        }
    }
    Tensor::from_vec(v, (b, t, c), x.device())
}

/// The UNet's transformer block ([`crate::unet::TransformerBlock`]) on one
/// latent's tokens: `t + SelfAttn(LN1 t)`, `+ CrossAttn(LN2 t, C)`, `+ MLP(LN3 t)`:
/// a [`Layer`] (its `ln2` the block's `ln3`) with a cross-attention between.
#[derive(Debug, Clone)]
pub struct CrossLayer {
    layer: Layer,
    ln: Norm,
    q: Dense,
    kv: Dense,
    out: Dense,
}

impl CrossLayer {
    #[allow(clippy::too_many_arguments)]
    pub fn new(ln1: &LayerNorm, attn: (&Linear, &Linear), ln2: &LayerNorm, cross: (&Linear, &Linear, &Linear),
               ln3: &LayerNorm, mlp: (&Linear, &Linear), heads: usize) -> Result<Self> {
        let layer = Layer::new((ln1, attn.0, attn.1, ln3, mlp.0, mlp.1), heads)?;
        let l = CrossLayer { layer, ln: Norm::new(ln2)?, q: Dense::new(cross.0)?, kv: Dense::new(cross.1)?, out: Dense::new(cross.2)? };
        let w = l.layer.width();
        if l.q.d_in() != w || l.q.d_out() != w || l.kv.d_out() != 2 * w || l.out.d_in() != w || l.out.d_out() != w {
            candle_core::bail!("a UNet transformer block of width {w} has a mismatched cross-attention");
        }
        Ok(l)
    }

    /// `x`: n tokens (n, c), in place; `cond`: (n_c, cond_width).
    pub fn forward(&self, x: &mut [f32], n: usize, cond: &[f32], n_c: usize, s: &mut Scratch) -> Result<()> {
        let w = self.layer.width();
        if x.len() != n * w || cond.len() != n_c * self.kv.d_in() || n_c == 0 {
            candle_core::bail!("{} token values for {n} x {w}, or {} condition values for {n_c} x {}", x.len(), cond.len(),
                               self.kv.d_in());
        }
        let (h, d) = (self.layer.heads, w / self.layer.heads);
        self.layer.self_attention(x, n, false, s, None);
        self.ln.forward(x, &mut s.h);
        s.qkv.resize(n * w, 0.0);
        self.q.forward(&s.h, n, &mut s.qkv, false);
        s.kv.resize(n_c * 2 * w, 0.0);
        self.kv.forward(cond, n_c, &mut s.kv, false);
        s.y.clear();
        s.y.resize(n * w, 0.0);
        let (q, k, v) = (Rows { data: &s.qkv, ld: w, off: 0 }, Rows { data: &s.kv, ld: 2 * w, off: 0 },
                         Rows { data: &s.kv, ld: 2 * w, off: w });
        attend(q, k, v, n, n_c, h, d, false, &mut s.att, &mut s.keys, &mut s.values, &mut s.y);
        self.out.forward(&s.y, n, x, true);
        self.layer.feed_forward(x, n, s);
        Ok(())
    }
}

/// A 3x3 convolution, stride 1, zero padding 1, on one image `x` (cin, h, w)
/// -> `out` (cout, h, w): the weights (cout, cin·9) row-major are the left
/// operand of [`gemm`], and the input is packed straight into its panels
/// (im2col in panel order: 16 output pixels a panel, one row a tap). With
/// `upsample`, `x` is (cin, h/2, w/2) read at (y/2, x/2): a nearest 2x
/// upsampling fused into the packing.
#[allow(clippy::too_many_arguments)]
pub fn conv3(x: &[f32], cin: usize, h: usize, w: usize, upsample: bool, weight: &[f32], bias: &[f32], out: &mut [f32],
             packed: &mut Packed, row: &mut Vec<f32>) {
    let cout = bias.len();
    let hw = h * w;
    let k = cin * 9;
    let (sh, sw) = if upsample { (h / 2, w / 2) } else { (h, w) };
    assert!(x.len() == cin * sh * sw && weight.len() == cout * k && out.len() == cout * hw, "conv3: bad sizes");
    let panels = hw.div_ceil(NR);
    packed.p.clear();
    packed.p.resize(panels * k * NR, 0.0);
    packed.k = k;
    packed.n = hw;
    row.clear();
    row.resize(panels * NR + hw, 0.0);
    let (row, up) = row.split_at_mut(panels * NR);
    for ci in 0..cin {
        let mut plane = &x[ci * sh * sw..][..sh * sw];
        if upsample {
            // this channel upsampled (h, w), one plane at a time
            for y in 0..h {
                let src = &plane[(y / 2) * sw..][..sw];
                for (pair, v) in up[y * w..][..w].chunks_exact_mut(2).zip(src) {
                    pair[0] = *v;
                    pair[1] = *v;
                }
                if w % 2 == 1 {
                    up[y * w + w - 1] = src[(w - 1) / 2];
                }
            }
            plane = &up[..hw];
        }
        for tap in 0..9 {
            let (ky, kx) = (tap / 3, tap % 3);
            // the tap's im2col row: out pixel (y, xx) reads (y + ky - 1, xx + kx - 1), as whole-row copies
            for y in 0..h {
                let dst = &mut row[y * w..][..w];
                let sy = y + ky;
                if sy == 0 || sy > h {
                    dst.fill(0.0);
                    continue;
                }
                let src = &plane[(sy - 1) * w..][..w];
                match kx {
                    0 => {
                        dst[0] = 0.0;
                        dst[1..].copy_from_slice(&src[..w - 1]);
                    }
                    1 => dst.copy_from_slice(src),
                    _ => {
                        dst[..w - 1].copy_from_slice(&src[1..]);
                        dst[w - 1] = 0.0;
                    }
                }
            }
            let kk = ci * 9 + tap;
            for pi in 0..panels {
                packed.p[(pi * k + kk) * NR..][..NR].copy_from_slice(&row[pi * NR..][..NR]);
            }
        }
    }
    for (o, b) in out.chunks_exact_mut(hw).zip(bias) {
        o.iter_mut().for_each(|v| *v = *b);
    }
    gemm(weight, k, cout, packed, None, out, hw, true);
}
