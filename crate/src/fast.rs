//! Plain f32 loops over row-major buffers for the ops where candle's cost
//! more in dispatch, allocation and strided copies than in arithmetic at
//! these sizes (tens of positions, widths of 24–192, one image): the pre-LN
//! transformer block ([`crate::nn::Block`]: Φ_V, ψ, the Stage I prefix, the
//! conditioner's self-attention, and through [`crate::decode::TokenDecoder`]
//! one narration token at a time), the UNet's transformer block
//! ([`CrossLayer`]), the 3x3 convolution ([`conv3`], for [`crate::nn::Conv3`]:
//! stride 1 or 2, a fused 2x upsampling, SiLU on its input, an extra bias and
//! a residual), the 1x1 convolution ([`conv1`]) and GroupNorm with its SiLU
//! ([`group_norm`]). All of it is one packed, register-tiled matrix product
//! ([`gemm`]: AVX2 and FMA picked at run time natively; plain loops
//! elsewhere, which the compiler vectorizes for wasm's `simd128`) and a few
//! passes over the rows, with a branch-free `exp` for SiLU and softmax. A
//! one-row product over weights that were Q8_0 (a quantized file's) reads
//! them as their int8 blocks instead (AVX2; [`Dense`]): a token of narration
//! reads every weight once, and in f32 they do not fit this machine's L2.
//!
//! The same weights as the candle modules (packed once at load), the same
//! math to float rounding: `crate/tests/fast.rs`, `conv.rs`, `unet.rs` and
//! `cca.rs` compare every path with candle's reference on odd sizes, and the
//! models' parity tests compare the results with PyTorch. Measured in
//! docs/RESULTS.md ("The shorter prefix, the plain-loop kernels…" and "The
//! int8 narration and the fused kernels").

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

/// One tile of `MR` rows by `NR` columns, the sum over k split into `U`
/// interleaved partial sums: an FMA waits ~4 cycles on its accumulator and
/// two issue a cycle, so a tile needs about 8 independent chains to keep the
/// units busy; `2 * MR * U` are in flight (U = 4 for a single row: the
/// narration's one token at a time, else latency-bound at a quarter speed).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const MR: usize, const U: usize>(a: &[f32], lda: usize, panel: &[f32], k: usize) -> [[f32; NR]; MR] {
    use std::arch::x86_64::*;
    assert!(a.len() >= (MR - 1) * lda + k && panel.len() >= k * NR);
    let (ap, bp) = (a.as_ptr(), panel.as_ptr());
    let mut c0 = [[_mm256_setzero_ps(); MR]; U];
    let mut c1 = [[_mm256_setzero_ps(); MR]; U];
    let mut kk = 0;
    while kk + U <= k {
        for u in 0..U {
            // SAFETY: kk + u < k, r < MR: in bounds by the assert.
            let b0 = _mm256_loadu_ps(bp.add((kk + u) * NR));
            let b1 = _mm256_loadu_ps(bp.add((kk + u) * NR + 8));
            for r in 0..MR {
                let av = _mm256_set1_ps(*ap.add(r * lda + kk + u));
                c0[u][r] = _mm256_fmadd_ps(av, b0, c0[u][r]);
                c1[u][r] = _mm256_fmadd_ps(av, b1, c1[u][r]);
            }
        }
        kk += U;
    }
    while kk < k {
        let b0 = _mm256_loadu_ps(bp.add(kk * NR));
        let b1 = _mm256_loadu_ps(bp.add(kk * NR + 8));
        for r in 0..MR {
            let av = _mm256_set1_ps(*ap.add(r * lda + kk));
            c0[0][r] = _mm256_fmadd_ps(av, b0, c0[0][r]);
            c1[0][r] = _mm256_fmadd_ps(av, b1, c1[0][r]);
        }
        kk += 1;
    }
    let mut t = [[0f32; NR]; MR];
    for r in 0..MR {
        let (mut s0, mut s1) = (c0[0][r], c1[0][r]);
        for u in 1..U {
            s0 = _mm256_add_ps(s0, c0[u][r]);
            s1 = _mm256_add_ps(s1, c1[u][r]);
        }
        _mm256_storeu_ps(t[r].as_mut_ptr(), s0);
        _mm256_storeu_ps(t[r].as_mut_ptr().add(8), s1);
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
            store(&tile_avx2::<MR, 1>(&a[i * lda..], lda, panel, k), MR, i, c0, nc, bias, c, ldc, add);
            i += MR;
        }
        if i == m {
            continue;
        }
        let a = &a[i * lda..];
        match m - i {
            1 => store(&tile_avx2::<1, 4>(a, lda, panel, k), 1, i, c0, nc, bias, c, ldc, add),
            2 => store(&tile_avx2::<2, 2>(a, lda, panel, k), 2, i, c0, nc, bias, c, ldc, add),
            3 => store(&tile_avx2::<3, 2>(a, lda, panel, k), 3, i, c0, nc, bias, c, ldc, add),
            4 => store(&tile_avx2::<4, 1>(a, lda, panel, k), 4, i, c0, nc, bias, c, ldc, add),
            _ => store(&tile_avx2::<5, 1>(a, lda, panel, k), 5, i, c0, nc, bias, c, ldc, add),
        }
    }
}

/// Weights per Q8_0 block (candle's `BlockQ8_0`: 32 int8 along the input
/// dimension and one scale).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const QK: usize = 32;

/// W (n, k) row-major as the Q8_0 blocks it was dequantized from, in
/// [`Packed`]'s panel order: panel `pi` (16 output columns), block `kb` (32
/// rows of k) holds `q[((pi * kbs + kb) * QK + kk) * NR + j]` and the scales
/// `d[(pi * kbs + kb) * NR + j]`; w = q · d exactly. A quarter of the f32
/// bytes: the one-row product (the narration a token at a time) reads every
/// weight once per token, and the student's 2-block model in f32 (3.9 MB)
/// does not fit this machine's 2 MB L2, so that product waits on memory.
#[derive(Debug, Clone)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
struct QPanels {
    q: Vec<i8>,
    d: Vec<f32>,
    k: usize,
    n: usize,
}

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
impl QPanels {
    /// W (n, k) as `get(col, row)` (W's row `col` is C's column), if every block of 32 along k is exactly q · d
    /// with |q| <= 127 and d = max|w| / 127 (weights that were Q8_0, as a
    /// quantized file's are after loading; candle rounds d to f16, and
    /// 127 · d is then exact in f32, so requantizing finds the same q and d).
    /// `None` for anything else (f32 weights, k not a multiple of 32).
    fn exact(n: usize, k: usize, get: impl Fn(usize, usize) -> f32) -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        if !avx2 || k == 0 || k % QK != 0 {
            return None;
        }
        let (panels, kbs) = (n.div_ceil(NR), k / QK);
        let mut p = QPanels { q: vec![0; panels * k * NR], d: vec![0.0; panels * kbs * NR], k, n };
        for j in 0..n {
            let (pi, jj) = (j / NR, j % NR);
            for kb in 0..kbs {
                let blk: [f32; QK] = std::array::from_fn(|kk| get(j, kb * QK + kk));
                let d = blk.iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0;
                for (kk, &v) in blk.iter().enumerate() {
                    let q = if d == 0.0 { 0.0 } else { (v / d).round() };
                    if q.abs() > 127.0 || q * d != v {
                        return None;
                    }
                    p.q[((pi * kbs + kb) * QK + kk) * NR + jj] = q as i8;
                }
                p.d[(pi * kbs + kb) * NR + jj] = d;
            }
        }
        Some(p)
    }
}

/// `c (+)= a · B (+ bias)` for one row `a` (k) of B as Q8_0 panels: per
/// panel and block, the 32 products in f32 and then times the 16 scales.
/// AVX2 only: [`QPanels::exact`] builds none elsewhere. In wasm (simd128, no
/// FMA) the int8 widening costs more than the bytes it saves: the shipped
/// student's Stage I took 9.5 ms a frame with it (written in wasm32
/// intrinsics) and 9.0 with the f32 tiles (docs/RESULTS.md).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gemv_q8(a: &[f32], b: &QPanels, bias: Option<&[f32]>, c: &mut [f32], add: bool) {
    use std::arch::x86_64::*;
    let kbs = b.k / QK;
    assert!(b.q.len() >= b.n.div_ceil(NR) * kbs * QK * NR && b.d.len() >= b.n.div_ceil(NR) * kbs * NR);
    for pi in 0..b.n.div_ceil(NR) {
        let (mut acc0, mut acc1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        for kb in 0..kbs {
            let blk = pi * kbs + kb;
            // SAFETY: blk < panels * kbs and kk < QK: in the buffers by the assert; a has k values.
            let qp = b.q.as_ptr().add(blk * QK * NR);
            let ap = a.as_ptr().add(kb * QK);
            // four interleaved partial sums a half (see tile_avx2)
            let mut s0 = [_mm256_setzero_ps(); 4];
            let mut s1 = [_mm256_setzero_ps(); 4];
            for kk in (0..QK).step_by(4) {
                for u in 0..4 {
                    let row = _mm_loadu_si128(qp.add((kk + u) * NR) as *const __m128i);
                    let lo = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(row));
                    let hi = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_srli_si128::<8>(row)));
                    let av = _mm256_set1_ps(*ap.add(kk + u));
                    s0[u] = _mm256_fmadd_ps(av, lo, s0[u]);
                    s1[u] = _mm256_fmadd_ps(av, hi, s1[u]);
                }
            }
            let t0 = _mm256_add_ps(_mm256_add_ps(s0[0], s0[1]), _mm256_add_ps(s0[2], s0[3]));
            let t1 = _mm256_add_ps(_mm256_add_ps(s1[0], s1[1]), _mm256_add_ps(s1[2], s1[3]));
            let dp = b.d.as_ptr().add(blk * NR);
            acc0 = _mm256_fmadd_ps(t0, _mm256_loadu_ps(dp), acc0);
            acc1 = _mm256_fmadd_ps(t1, _mm256_loadu_ps(dp.add(8)), acc1);
        }
        let mut t = [[0f32; NR]; 1];
        _mm256_storeu_ps(t[0].as_mut_ptr(), acc0);
        _mm256_storeu_ps(t[0].as_mut_ptr().add(8), acc1);
        store(&t, 1, 0, pi * NR, NR.min(b.n - pi * NR), bias, c, b.n, add);
    }
}

/// `y = x W^T + b` of a candle [`Linear`], W packed; a W that was Q8_0 (a
/// quantized file's) also as its int8 blocks, which one-row products read,
/// built at the first one (so the layers that only ever see many rows, Φ_V's
/// and the UNet's, cost neither the memory nor the load time).
#[derive(Debug, Clone)]
pub struct Dense {
    w: Packed,
    q: std::sync::OnceLock<Option<QPanels>>,
    b: Option<Vec<f32>>,
}

impl Dense {
    pub fn new(l: &Linear) -> Result<Self> {
        let (d_out, d_in) = l.weight().dims2()?;
        let w = l.weight().flatten_all()?.to_vec1::<f32>()?;
        let b = l.bias().map(|b| b.to_vec1::<f32>()).transpose()?;
        Ok(Dense { w: Packed::new(d_in, d_out, |kk, j| w[j * d_in + kk]), q: std::sync::OnceLock::new(), b })
    }

    /// The int8 blocks, found at the first call (`None`: not Q8_0 weights, or no AVX2).
    fn q8(&self) -> Option<&QPanels> {
        let (k, p) = (self.w.k, &self.w.p);
        // Packed's panel order: W's row j, column kk at p[((j / NR) * k + kk) * NR + j % NR]
        self.q.get_or_init(|| QPanels::exact(self.w.n, k, |j, kk| p[((j / NR) * k + kk) * NR + j % NR])).as_ref()
    }

    /// Whether one-row products read the weights as Q8_0 blocks.
    pub fn is_q8(&self) -> bool {
        self.q8().is_some()
    }

    pub fn d_in(&self) -> usize {
        self.w.k
    }

    pub fn d_out(&self) -> usize {
        self.w.n
    }

    /// `m` rows of `x` (m, d_in) -> `out` (m, d_out), or added to it with `add`.
    pub fn forward(&self, x: &[f32], m: usize, out: &mut [f32], add: bool) {
        #[cfg(target_arch = "x86_64")]
        if let Some(q) = if m == 1 { self.q8() } else { None } {
            assert!(x.len() >= q.k && out.len() >= q.n, "Dense: buffers too small");
            // SAFETY: a q exists only where the CPU has AVX2 and FMA (QPanels::exact); sizes checked.
            unsafe { gemv_q8(x, q, self.b.as_deref(), out, add) };
            return;
        }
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

/// How a 3x3 convolution samples its input (padding 1 in every case).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sample {
    /// Stride 1: the output is the input's size.
    Same,
    /// A nearest 2x upsampling first (fused into the packing): twice the size.
    Up,
    /// Stride 2: (h + 1) / 2 by (w + 1) / 2.
    Down,
}

impl Sample {
    /// The output size of an (h, w) input.
    pub fn out_size(self, h: usize, w: usize) -> (usize, usize) {
        match self {
            Sample::Same => (h, w),
            Sample::Up => (2 * h, 2 * w),
            Sample::Down => (h.div_ceil(2), w.div_ceil(2)),
        }
    }
}

/// One image's 3x3 convolution: its input, how it is sampled, and what is
/// fused around the product.
#[derive(Debug, Clone, Copy)]
pub struct Conv3In<'a> {
    /// (cin, h, w), row-major.
    pub x: &'a [f32],
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub sample: Sample,
    /// SiLU on the input first (what precedes most of the models' convolutions).
    pub silu: bool,
    /// Added to the bias, one a channel (the UNet's timestep embedding).
    pub extra_bias: Option<&'a [f32]>,
    /// Added to the output instead of overwriting it (a residual already in `out`).
    pub add: bool,
}

/// Buffers a convolution reuses between calls.
#[derive(Debug, Clone)]
pub struct ConvScratch {
    packed: Packed,
    row: Vec<f32>,
    plane: Vec<f32>,
}

impl Default for ConvScratch {
    fn default() -> Self {
        ConvScratch { packed: Packed { p: Vec::new(), k: 0, n: 0 }, row: Vec::new(), plane: Vec::new() }
    }
}

/// A 3x3 convolution, zero padding 1, on one image -> `out` (cout, oh, ow)
/// ([`Sample::out_size`]): the weights (cout, cin·9) row-major are the left
/// operand of [`gemm`], and the input is packed straight into its panels
/// (im2col in panel order: 16 output pixels a panel, one row a tap), with
/// the SiLU and the upsampling applied a plane at a time on the way.
pub fn conv3(c: Conv3In, weight: &[f32], bias: &[f32], out: &mut [f32], s: &mut ConvScratch) {
    let Conv3In { x, cin, h: ih, w: iw, sample, silu: act, extra_bias, add } = c;
    let cout = bias.len();
    let (h, w) = sample.out_size(ih, iw);
    let hw = h * w;
    let k = cin * 9;
    assert!(x.len() == cin * ih * iw && weight.len() == cout * k && out.len() == cout * hw, "conv3: bad sizes");
    assert!(extra_bias.is_none_or(|e| e.len() == cout), "conv3: one extra bias a channel");
    let panels = hw.div_ceil(NR);
    let packed = &mut s.packed;
    packed.p.clear();
    packed.p.resize(panels * k * NR, 0.0);
    packed.k = k;
    packed.n = hw;
    s.row.clear();
    s.row.resize(panels * NR, 0.0);
    let row = &mut s.row;
    // the plane as the taps read it: (h, w) for Same and Up (upsampled), the input's (ih, iw) for Down
    let (ph, pw) = if sample == Sample::Down { (ih, iw) } else { (h, w) };
    s.plane.resize(ph * pw + ih * iw, 0.0);
    let (plane_buf, act_buf) = s.plane.split_at_mut(ph * pw);
    for ci in 0..cin {
        let mut src = &x[ci * ih * iw..][..ih * iw];
        if act {
            act_buf.copy_from_slice(src);
            silu(act_buf);
            src = act_buf;
        }
        let plane: &[f32] = if sample == Sample::Up {
            for y in 0..h {
                let srow = &src[(y / 2) * iw..][..iw];
                for (pair, v) in plane_buf[y * w..][..w].chunks_exact_mut(2).zip(srow) {
                    pair[0] = *v;
                    pair[1] = *v;
                }
                if w % 2 == 1 {
                    plane_buf[y * w + w - 1] = srow[(w - 1) / 2];
                }
            }
            plane_buf
        } else {
            src
        };
        for tap in 0..9 {
            let (ky, kx) = (tap / 3, tap % 3);
            // the tap's im2col row: out pixel (y, xx) reads (st·y + ky - 1, st·xx + kx - 1)
            for y in 0..h {
                let dst = &mut row[y * w..][..w];
                let sy = if sample == Sample::Down { 2 * y + ky } else { y + ky };
                if sy == 0 || sy > ph {
                    dst.fill(0.0);
                    continue;
                }
                let srow = &plane[(sy - 1) * pw..][..pw];
                if sample == Sample::Down {
                    for (xx, d) in dst.iter_mut().enumerate() {
                        let sx = 2 * xx + kx;
                        *d = if sx == 0 || sx > pw { 0.0 } else { srow[sx - 1] };
                    }
                    continue;
                }
                match kx {
                    0 => {
                        dst[0] = 0.0;
                        dst[1..].copy_from_slice(&srow[..w - 1]);
                    }
                    1 => dst.copy_from_slice(srow),
                    _ => {
                        dst[..w - 1].copy_from_slice(&srow[1..]);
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
    for (co, (o, b)) in out.chunks_exact_mut(hw).zip(bias).enumerate() {
        let b = b + extra_bias.map_or(0.0, |e| e[co]);
        if add {
            o.iter_mut().for_each(|v| *v += b);
        } else {
            o.iter_mut().for_each(|v| *v = b);
        }
    }
    gemm(weight, k, cout, packed, None, out, hw, true);
}

/// A 1x1 convolution on one image: `out` (cout, hw) = W (cout, cin) · x
/// (cin, hw) + bias, or added to `out` with `add`.
#[allow(clippy::too_many_arguments)]
pub fn conv1(x: &[f32], cin: usize, hw: usize, weight: &[f32], bias: &[f32], out: &mut [f32], add: bool, packed: &mut Packed) {
    let cout = bias.len();
    assert!(x.len() == cin * hw && weight.len() == cout * cin && out.len() == cout * hw, "conv1: bad sizes");
    packed.refill(cin, hw, |k, j| x[k * hw + j]);
    // the bias is a row's (an output channel's), not a column's as gemm's
    for (o, b) in out.chunks_exact_mut(hw).zip(bias) {
        if add {
            o.iter_mut().for_each(|v| *v += b);
        } else {
            o.iter_mut().for_each(|v| *v = *b);
        }
    }
    gemm(weight, cin, cout, packed, None, out, hw, true);
}

/// GroupNorm of one image `x` (c, hw) into `out` (candle's: over each
/// group's channels and pixels, the biased variance, then the per-channel
/// affine), then SiLU with `act`.
#[allow(clippy::too_many_arguments)]
pub fn group_norm(x: &[f32], c: usize, hw: usize, groups: usize, gamma: &[f32], beta: &[f32], eps: f32, act: bool,
                  out: &mut [f32]) {
    assert!(groups > 0 && c % groups == 0 && x.len() == c * hw && out.len() == c * hw && gamma.len() == c && beta.len() == c,
            "group_norm: bad sizes");
    let per = c / groups * hw;
    for (g, (xg, og)) in x.chunks_exact(per).zip(out.chunks_exact_mut(per)).enumerate() {
        let n = per as f32;
        let mean = xg.iter().sum::<f32>() / n;
        let var = xg.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (ch, (xc, oc)) in xg.chunks_exact(hw).zip(og.chunks_exact_mut(hw)).enumerate() {
            let (ga, be) = (gamma[g * (c / groups) + ch], beta[g * (c / groups) + ch]);
            for (o, v) in oc.iter_mut().zip(xc) {
                *o = (v - mean) * inv * ga + be;
            }
        }
        if act {
            silu(og);
        }
    }
}
