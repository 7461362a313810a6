//! One-row products over int8 weights: W as the Q8_0 blocks of a
//! quantized weight file (candle's `BlockQ8_0`: an f16 scale and 32 int8
//! along the input dimension), laid out in [`Packed`](super::gemm::Packed)'s
//! panel order. A quarter of the f32 bytes: a one-row product (a token of
//! narration) reads every weight once, and f32 weights of a few megabytes
//! do not fit an L2 cache, so that product waits on memory. AVX2 only: in
//! wasm (simd128, no FMA) the int8 widening costs more than the bytes save
//! (docs/ARCHITECTURE.md).

#[cfg(target_arch = "x86_64")]
use super::gemm::store;
use super::gemm::NR;

/// Weights per Q8_0 block.
pub const QK: usize = 32;
/// Bytes per Q8_0 block: the f16 scale, then 32 int8.
pub const BLOCK_BYTES: usize = 2 + QK;

/// W (n, k) as Q8_0 blocks in panel order: panel `pi` (16 output columns),
/// block `kb` (32 rows of k) holds `q[((pi * kbs + kb) * QK + kk) * NR + j]`
/// and the scales `d[(pi * kbs + kb) * NR + j]`; w = q · d.
#[derive(Debug, Clone)]
pub struct QPanels {
    q: Vec<i8>,
    d: Vec<f32>,
    k: usize,
    n: usize,
}

/// An IEEE half-precision value's bits as f32 (exact).
fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let (e, m) = ((h >> 10) & 0x1f, (h & 0x3ff) as f32);
    sign * match e {
        0 => m * (2f32).powi(-24),
        31 if m == 0.0 => f32::INFINITY,
        31 => f32::NAN,
        _ => (1.0 + m / 1024.0) * (2f32).powi(e as i32 - 15),
    }
}

impl QPanels {
    /// Whether this CPU runs [`gemv_q8`].
    pub fn supported() -> bool {
        #[cfg(target_arch = "x86_64")]
        return std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        #[cfg(not(target_arch = "x86_64"))]
        false
    }

    /// W (n, k) row-major from its Q8_0 blocks as a weight file stores them
    /// (blocks along each row, so k must be a multiple of 32); `None` where
    /// k is not, the bytes do not hold n · k / 32 blocks, or the CPU has no
    /// [`gemv_q8`].
    pub fn from_blocks(n: usize, k: usize, blocks: &[u8]) -> Option<Self> {
        if !Self::supported() || k == 0 || k % QK != 0 || blocks.len() != n * (k / QK) * BLOCK_BYTES {
            return None;
        }
        let (panels, kbs) = (n.div_ceil(NR), k / QK);
        let mut p = QPanels { q: vec![0; panels * k * NR], d: vec![0.0; panels * kbs * NR], k, n };
        for j in 0..n {
            let (pi, jj) = (j / NR, j % NR);
            for kb in 0..kbs {
                let blk = &blocks[(j * kbs + kb) * BLOCK_BYTES..][..BLOCK_BYTES];
                p.d[(pi * kbs + kb) * NR + jj] = f16_to_f32(u16::from_le_bytes([blk[0], blk[1]]));
                for (kk, &q) in blk[2..].iter().enumerate() {
                    p.q[((pi * kbs + kb) * QK + kk) * NR + jj] = q as i8;
                }
            }
        }
        Some(p)
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn n(&self) -> usize {
        self.n
    }
}

/// `c (+)= a · B (+ bias)` for one row `a` (k) of B as Q8_0 panels: per
/// panel and block, the 32 products in f32 and then times the 16 scales.
/// AVX2 only ([`QPanels::supported`]).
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

/// `c (+)= a · B (+ bias)` for one row `a` (k) over int8 panels.
pub fn gemv(a: &[f32], b: &QPanels, bias: Option<&[f32]>, c: &mut [f32], add: bool) {
    assert!(a.len() >= b.k && c.len() >= b.n && bias.is_none_or(|x| x.len() >= b.n), "gemv: buffers too small");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a QPanels exists only where the CPU has AVX2 and FMA (`from_blocks`); sizes checked above.
    unsafe {
        gemv_q8(a, b, bias, c, add)
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("no QPanels are built without AVX2: {}", (a.len(), bias.is_some(), c.len(), add).0)
}
