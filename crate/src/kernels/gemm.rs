//! The packed, register-tiled matrix product every layer runs on: B packed
//! once as panels of [`NR`] columns, tiles of rows by two AVX registers
//! (AVX2 and FMA picked at run time natively; in wasm `simd128` tiles, with
//! relaxed-simd's fused multiply-add in a build that enables it; plain loops
//! elsewhere).

/// Columns of a packed panel (two AVX registers).
pub const NR: usize = 16;

/// B (k, n) of `C = A · B` packed as panels of 16 columns (`NR`), each (k, NR)
/// row-major and zero-padded past column n.
#[derive(Debug, Clone)]
pub struct Packed {
    pub(crate) p: Vec<f32>,
    pub(crate) k: usize,
    pub(crate) n: usize,
}

impl Default for Packed {
    fn default() -> Self {
        Packed { p: Vec::new(), k: 0, n: 0 }
    }
}

impl Packed {
    /// From `get(row, col)` of a (k, n) matrix.
    pub fn new(k: usize, n: usize, get: impl Fn(usize, usize) -> f32) -> Self {
        let mut p = Packed::default();
        p.refill(k, n, get);
        p
    }

    /// Refills a packed buffer in place (attention's keys and values, once a
    /// head), keeping its allocation.
    pub fn refill(&mut self, k: usize, n: usize, get: impl Fn(usize, usize) -> f32) {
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

    /// Rows of B (its k).
    pub fn k(&self) -> usize {
        self.k
    }

    /// Columns of B (its n).
    pub fn n(&self) -> usize {
        self.n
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
    #[cfg(target_arch = "wasm32")]
    if b.k > 0 {
        // SAFETY: the bounds are checked above and in the tiles (k > 0: the panels are not empty); simd128 is a
        // compile-time feature of this build.
        unsafe { wasm::gemm(a, lda, m, b, bias, c, ldc, add) };
        return;
    }
    #[allow(unreachable_code)]
    gemm_plain(a, lda, m, b, bias, c, ldc, add)
}

/// Writes one tile's `mr` rows and `nc` columns into C.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn store<const MR: usize>(t: &[[f32; NR]; MR], mr: usize, i: usize, c0: usize, nc: usize, bias: Option<&[f32]>,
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

/// The wasm tiles: four rows by one half of a panel (8 columns), two rows
/// by a whole panel, and one row with the sum over k split in two — 8
/// accumulators each, which V8 keeps in registers. The 12 of a three-row
/// tile (as the x86 tiles hold) it spilled around the loop's stack check on
/// every k (docs/ARCHITECTURE.md, "The kernels", has the frame before and
/// after). Relaxed-simd's fused multiply-add in a build that enables it.
#[cfg(target_arch = "wasm32")]
mod wasm {
    use super::{store, Packed, NR};
    use crate::kernels::math::madd;
    use core::arch::wasm32::*;

    #[inline(always)]
    unsafe fn load4(b: *const f32) -> [v128; 4] {
        [v128_load(b as *const v128), v128_load(b.add(4) as *const v128), v128_load(b.add(8) as *const v128),
         v128_load(b.add(12) as *const v128)]
    }

    /// Four rows by the half of a panel from column `h` (0 or 8), into `t`'s columns h..h + 8.
    #[inline(always)]
    unsafe fn tile4h(a: &[f32], lda: usize, panel: &[f32], k: usize, h: usize, t: &mut [[f32; NR]; 4]) {
        assert!(a.len() >= 3 * lda + k && panel.len() >= k * NR && h + 8 <= NR);
        let (ap, bp) = (a.as_ptr(), panel.as_ptr().add(h));
        let mut c = [[f32x4_splat(0.0); 2]; 4];
        for kk in 0..k {
            // SAFETY: kk < k, r < 4, h + 8 <= NR: in bounds by the assert.
            let v0 = v128_load(bp.add(kk * NR) as *const v128);
            let v1 = v128_load(bp.add(kk * NR + 4) as *const v128);
            for r in 0..4 {
                let av = v128_load32_splat(ap.add(r * lda + kk) as *const u32);
                c[r][0] = madd(av, v0, c[r][0]);
                c[r][1] = madd(av, v1, c[r][1]);
            }
        }
        for r in 0..4 {
            v128_store(t[r].as_mut_ptr().add(h) as *mut v128, c[r][0]);
            v128_store(t[r].as_mut_ptr().add(h + 4) as *mut v128, c[r][1]);
        }
    }

    #[inline(always)]
    unsafe fn tile2(a: &[f32], lda: usize, panel: &[f32], k: usize) -> [[f32; NR]; 2] {
        assert!(a.len() >= lda + k && panel.len() >= k * NR);
        let (ap, bp) = (a.as_ptr(), panel.as_ptr());
        let mut c = [[f32x4_splat(0.0); 4]; 2];
        for kk in 0..k {
            // SAFETY: kk < k, r < 2: in bounds by the assert.
            let v = load4(bp.add(kk * NR));
            for r in 0..2 {
                let av = v128_load32_splat(ap.add(r * lda + kk) as *const u32);
                for q in 0..4 {
                    c[r][q] = madd(av, v[q], c[r][q]);
                }
            }
        }
        let mut t = [[0f32; NR]; 2];
        for r in 0..2 {
            for q in 0..4 {
                v128_store(t[r].as_mut_ptr().add(4 * q) as *mut v128, c[r][q]);
            }
        }
        t
    }

    /// One row: the even and the odd k summed apart (a single row's four
    /// accumulators would wait on their own latency).
    #[inline(always)]
    unsafe fn tile1(a: &[f32], panel: &[f32], k: usize) -> [[f32; NR]; 1] {
        assert!(a.len() >= k && panel.len() >= k * NR);
        let (ap, bp) = (a.as_ptr(), panel.as_ptr());
        let mut c = [[f32x4_splat(0.0); 4]; 2];
        let mut kk = 0;
        while kk + 2 <= k {
            // SAFETY: kk + 1 < k: in bounds by the assert.
            for u in 0..2 {
                let v = load4(bp.add((kk + u) * NR));
                let av = v128_load32_splat(ap.add(kk + u) as *const u32);
                for q in 0..4 {
                    c[u][q] = madd(av, v[q], c[u][q]);
                }
            }
            kk += 2;
        }
        if kk < k {
            let v = load4(bp.add(kk * NR));
            let av = v128_load32_splat(ap.add(kk) as *const u32);
            for q in 0..4 {
                c[0][q] = madd(av, v[q], c[0][q]);
            }
        }
        let mut t = [[0f32; NR]; 1];
        for q in 0..4 {
            v128_store(t[0].as_mut_ptr().add(4 * q) as *mut v128, f32x4_add(c[0][q], c[1][q]));
        }
        t
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn gemm(a: &[f32], lda: usize, m: usize, b: &Packed, bias: Option<&[f32]>, c: &mut [f32], ldc: usize,
                              add: bool) {
        let k = b.k;
        for pi in 0..b.n.div_ceil(NR) {
            let panel = &b.p[pi * k * NR..][..k * NR];
            let (c0, nc) = (pi * NR, NR.min(b.n - pi * NR));
            let mut i = 0;
            while i + 4 <= m {
                let mut t = [[0f32; NR]; 4];
                tile4h(&a[i * lda..], lda, panel, k, 0, &mut t);
                if nc > 8 {
                    tile4h(&a[i * lda..], lda, panel, k, 8, &mut t);
                }
                store(&t, 4, i, c0, nc, bias, c, ldc, add);
                i += 4;
            }
            if i + 2 <= m {
                store(&tile2(&a[i * lda..], lda, panel, k), 2, i, c0, nc, bias, c, ldc, add);
                i += 2;
            }
            if i < m {
                store(&tile1(&a[i * lda..], panel, k), 1, i, c0, nc, bias, c, ldc, add);
            }
        }
    }
}
