//! Convolutions of one image, row-major (c, h, w), computed directly (no
//! im2col matrix): the input is copied once into a zero-padded buffer (the
//! SiLU, a 2x nearest upsampling or, for stride 2, a split into even and odd
//! columns applied on the way), and a register tile of [`MR`] output
//! channels by 16 output pixels sums over k = (input channel, tap), reading
//! each tap's 16 pixels straight from that buffer at the tap's offset. The
//! weights are packed once ([`ConvWeights`]) so that a tile's weights for
//! one k lie side by side. Bias, an extra bias a channel and a residual are
//! fused into the tile's store. AVX2 and FMA are picked at run time
//! natively; wasm runs a block's tile in passes of at most 8 accumulators
//! on `simd128` (with `relaxed-simd`'s fused multiply-add in a build that
//! enables it); plain loops elsewhere.

use std::cell::RefCell;

use super::math::silu;

/// Output channels of a register tile (and of a block of packed weights).
pub const MR: usize = 6;
/// Output pixels of a register tile: two halves of [`HALF`], each read from
/// its own place (so a tile may span two rows of an image narrower than 16).
const NR: usize = 16;
const HALF: usize = 8;
/// Floats past the end of the padded buffer a tile's garbage lanes may read.
const SLACK: usize = NR + 2;


/// How a 3x3 convolution samples its input (padding 1 in every case).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sample {
    /// Stride 1: the output is the input's size.
    Same,
    /// A nearest 2x upsampling first (fused into the padding copy): twice the size.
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

/// A convolution's weights (cout, cin, taps) packed for the tiles: blocks of
/// up to [`MR`] output channels ([`blocks`]), each (k, mr) row-major with
/// k = input channel · taps + tap, and the bias.
#[derive(Debug, Clone)]
pub struct ConvWeights {
    w: Vec<f32>,
    bias: Vec<f32>,
    cin: usize,
    taps: usize,
}

/// The output channel blocks (first channel, channels) of a convolution of
/// `cout` channels: blocks of [`MR`], except that a last block of one or two
/// (whose tiles run at half speed: too few independent sums) is merged with
/// the one before and split in halves (32 channels: 6, 6, 6, 6, 4, 4).
fn blocks(cout: usize) -> impl Iterator<Item = (usize, usize)> {
    let (full, rest) = (cout / MR, cout % MR);
    let (full, tail) = if full > 0 && (rest == 1 || rest == 2) { (full - 1, MR + rest) } else { (full, rest) };
    let split = if tail > MR { [tail - tail / 2, tail / 2] } else { [tail, 0] };
    (0..full).map(|b| (b * MR, MR)).chain(split.into_iter().filter(|&n| n > 0).scan(full * MR, |co0, n| {
        let b = (*co0, n);
        *co0 += n;
        Some(b)
    }))
}

impl ConvWeights {
    /// From row-major (cout, cin · taps) weights and cout biases; `taps` 9
    /// for a 3x3 convolution, 1 for a 1x1.
    pub fn new(weight: &[f32], bias: &[f32], cin: usize, taps: usize) -> Self {
        let cout = bias.len();
        let k = cin * taps;
        assert_eq!(weight.len(), cout * k, "ConvWeights: (cout, cin · taps) weights");
        let mut w = vec![0f32; cout * k];
        for (co0, mr) in blocks(cout) {
            let block = &mut w[co0 * k..][..mr * k];
            for kk in 0..k {
                for r in 0..mr {
                    block[kk * mr + r] = weight[(co0 + r) * k + kk];
                }
            }
        }
        ConvWeights { w, bias: bias.to_vec(), cin, taps }
    }

    pub fn cout(&self) -> usize {
        self.bias.len()
    }

    pub fn cin(&self) -> usize {
        self.cin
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

/// Buffers the convolutions reuse between calls (one set a thread).
#[derive(Default)]
struct Scratch {
    padded: Vec<f32>,
    act: Vec<f32>,

    offsets: Vec<usize>,
    halves: Vec<(usize, usize, usize)>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// A 3x3 convolution, zero padding 1, on one image -> `out` (cout, oh, ow)
/// ([`Sample::out_size`]).
pub fn conv3(c: Conv3In, wt: &ConvWeights, out: &mut [f32]) {
    let Conv3In { x, cin, h: ih, w: iw, sample, silu: act, extra_bias, add } = c;
    let cout = wt.cout();
    let (h, w) = sample.out_size(ih, iw);
    assert!(wt.taps == 9 && wt.cin == cin, "conv3: weights of another shape");
    assert!(x.len() == cin * ih * iw && out.len() == cout * h * w, "conv3: bad sizes");
    assert!(extra_bias.is_none_or(|e| e.len() == cout), "conv3: one extra bias a channel");
    SCRATCH.with(|s| {
        let s = &mut *s.borrow_mut();
        // the padded planes: (h + 2, w + 2) of the (upsampled) input for Same and Up; for Down the input's
        // (ih + 2, iw + 2) split into its even and odd columns, each (ih + 2, rw) — so every tap reads 8
        // consecutive floats for 8 consecutive output pixels
        let (rw, plane, row_step) = match sample {
            Sample::Down => {
                let rw = (iw + 2).div_ceil(2) + 1;
                (rw, 2 * (ih + 2) * rw, 2 * rw)
            }
            _ => (w + 2, (h + 2) * (w + 2), w + 2),
        };
        s.padded.clear();
        s.padded.resize(cin * plane + SLACK, 0.0);
        s.act.resize(ih * iw, 0.0);
        for ci in 0..cin {
            let mut src = &x[ci * ih * iw..][..ih * iw];
            if act {
                // on the input, before the upsampling or the padding: the fewest exponentials
                s.act.copy_from_slice(src);
                silu(&mut s.act);
                src = &s.act;
            }
            let dst = &mut s.padded[ci * plane..][..plane];
            match sample {
                Sample::Same => {
                    for y in 0..ih {
                        dst[(y + 1) * rw + 1..][..iw].copy_from_slice(&src[y * iw..][..iw]);
                    }
                }
                Sample::Up => {
                    for y in 0..h {
                        let srow = &src[(y / 2) * iw..][..iw];
                        let drow = &mut dst[(y + 1) * rw + 1..][..w];
                        for (pair, v) in drow.chunks_exact_mut(2).zip(srow) {
                            pair[0] = *v;
                            pair[1] = *v;
                        }
                    }
                }
                Sample::Down => {
                    // padded column p = ix + 1 goes to plane p % 2, column p / 2
                    let half = (ih + 2) * rw;
                    for y in 0..ih {
                        for (ix, v) in src[y * iw..][..iw].iter().enumerate() {
                            let p = ix + 1;
                            dst[(p % 2) * half + (y + 1) * rw + p / 2] = *v;
                        }
                    }
                }
            }
        }
        s.offsets.clear();
        for ci in 0..cin {
            for ky in 0..3 {
                for kx in 0..3 {
                    s.offsets.push(match sample {
                        Sample::Down => ci * plane + (kx % 2) * (ih + 2) * rw + ky * rw + kx / 2,
                        _ => ci * plane + ky * rw + kx,
                    });
                }
            }
        }
        s.halves.clear();
        for y in 0..h {
            for x0 in (0..w).step_by(HALF) {
                s.halves.push((y * row_step + x0, y * w + x0, HALF.min(w - x0)));
            }
        }
        direct(&s.padded, &s.offsets, &s.halves, wt, extra_bias, out, h * w, add);
    })
}

/// A 1x1 convolution on one image: `out` (cout, hw) = W (cout, cin) · x
/// (cin, hw) + bias, or added to `out` with `add`.
pub fn conv1(x: &[f32], hw: usize, wt: &ConvWeights, out: &mut [f32], add: bool) {
    let (cin, cout) = (wt.cin, wt.cout());
    assert!(wt.taps == 1 && x.len() == cin * hw && out.len() == cout * hw, "conv1: bad sizes");
    SCRATCH.with(|s| {
        let s = &mut *s.borrow_mut();
        s.padded.clear();
        s.padded.extend_from_slice(x);
        s.padded.resize(x.len() + SLACK, 0.0);
        s.offsets.clear();
        s.offsets.extend((0..cin).map(|ci| ci * hw));
        s.halves.clear();
        s.halves.extend((0..hw).step_by(HALF).map(|p| (p, p, HALF.min(hw - p))));
        direct(&s.padded, &s.offsets, &s.halves, wt, None, out, hw, add);
    })
}

/// Every tile: blocks of [`MR`] output channels by pairs of half-tiles
/// `(source offset, output offset, valid pixels)`, k = `offsets.len()` a
/// channel; the bias and `extra` added in the store.
#[allow(clippy::too_many_arguments)]
fn direct(src: &[f32], offsets: &[usize], halves: &[(usize, usize, usize)], wt: &ConvWeights, extra: Option<&[f32]>,
          out: &mut [f32], hw: usize, add: bool) {
    let (k, cout, w) = (offsets.len(), wt.cout(), &wt.w);
    assert!(w.len() == cout * k && out.len() >= cout * hw, "conv: bad weights or output");
    let max_read = offsets.iter().max().copied().unwrap_or(0) + halves.iter().map(|h| h.0).max().unwrap_or(0) + HALF;
    assert!(max_read <= src.len(), "conv: the padded buffer is too short");
    for (co0, mr) in blocks(cout) {
        let a = &w[co0 * k..][..mr * k];
        let bias: [f32; MR] = std::array::from_fn(|r| {
            if r < mr {
                wt.bias[co0 + r] + extra.map_or(0.0, |e| e[co0 + r])
            } else {
                0.0
            }
        });
        for pair in halves.chunks(2) {
            let h0 = pair[0];
            let h1 = pair.get(1).copied().unwrap_or((h0.0, h0.1, 0));
            let t = tile(a, mr, k, src, offsets, h0.0, h1.0);
            for (r, row) in t.iter().enumerate().take(mr) {
                let o = &mut out[(co0 + r) * hw..][..hw];
                for (half, (_, at, n)) in [h0, h1].into_iter().enumerate() {
                    let dst = &mut o[at..][..n];
                    let vals = &row[half * HALF..][..n];
                    if add {
                        dst.iter_mut().zip(vals).for_each(|(d, v)| *d += v + bias[r]);
                    } else {
                        dst.iter_mut().zip(vals).for_each(|(d, v)| *d = v + bias[r]);
                    }
                }
            }
        }
    }
}

/// One tile's sums for `mr` (≤ [`MR`]) channels: row r, pixel j of the
/// first half = Σ_k a[k·mr + r] · src[offsets[k] + b0 + j], of the second
/// the same at b1.
#[inline]
fn tile(a: &[f32], mr: usize, k: usize, src: &[f32], offsets: &[usize], b0: usize, b1: usize) -> [[f32; NR]; MR] {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features; `direct` checked every read is inside `src`, and `a` holds k·mr.
        unsafe {
            return match mr {
                6 => avx2::tile::<6, 1>(a, k, src, offsets, b0, b1),
                5 => avx2::tile::<5, 1>(a, k, src, offsets, b0, b1),
                4 => avx2::tile::<4, 1>(a, k, src, offsets, b0, b1),
                3 => avx2::tile::<3, 2>(a, k, src, offsets, b0, b1),
                2 => avx2::tile::<2, 2>(a, k, src, offsets, b0, b1),
                _ => avx2::tile::<1, 4>(a, k, src, offsets, b0, b1),
            };
        }
    }
    #[cfg(target_arch = "wasm32")]
    {
        // SAFETY: as above; simd128 is a compile-time feature of this build.
        return unsafe { wasm::tile(a, mr, k, src, offsets, b0, b1) };
    }
    #[allow(unreachable_code)]
    tile_plain(a, mr, k, src, offsets, b0, b1)
}

/// The reference tile: plain loops.
fn tile_plain(a: &[f32], mr: usize, k: usize, src: &[f32], offsets: &[usize], b0: usize, b1: usize) -> [[f32; NR]; MR] {
    let mut t = [[0f32; NR]; MR];
    for (kk, &off) in offsets.iter().enumerate().take(k) {
        let s0 = &src[off + b0..][..HALF];
        let s1 = &src[off + b1..][..HALF];
        for (r, tr) in t.iter_mut().enumerate().take(mr) {
            let av = a[kk * mr + r];
            for j in 0..HALF {
                tr[j] += av * s0[j];
                tr[HALF + j] += av * s1[j];
            }
        }
    }
    t
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{HALF, MR, NR};
    use std::arch::x86_64::*;

    /// `M` channels by 16 pixels; the sum over k split into `U` interleaved
    /// partial sums for narrow tiles (an FMA waits ~4 cycles on its
    /// accumulator and two issue a cycle: about 8 chains keep the units busy).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn tile<const M: usize, const U: usize>(a: &[f32], k: usize, src: &[f32], offsets: &[usize],
                                                             b0: usize, b1: usize) -> [[f32; NR]; MR] {
        debug_assert!(a.len() >= k * M && offsets.len() >= k);
        let (ap, sp, op) = (a.as_ptr(), src.as_ptr(), offsets.as_ptr());
        let mut c0 = [[_mm256_setzero_ps(); M]; U];
        let mut c1 = [[_mm256_setzero_ps(); M]; U];
        let mut kk = 0;
        while kk + U <= k {
            for u in 0..U {
                // SAFETY (caller): offsets[kk + u] + b0/b1 + 8 <= src.len(); kk + u < k.
                let o = *op.add(kk + u);
                let v0 = _mm256_loadu_ps(sp.add(o + b0));
                let v1 = _mm256_loadu_ps(sp.add(o + b1));
                let w = ap.add((kk + u) * M);
                for r in 0..M {
                    let av = _mm256_broadcast_ss(&*w.add(r));
                    c0[u][r] = _mm256_fmadd_ps(av, v0, c0[u][r]);
                    c1[u][r] = _mm256_fmadd_ps(av, v1, c1[u][r]);
                }
            }
            kk += U;
        }
        while kk < k {
            let o = *op.add(kk);
            let v0 = _mm256_loadu_ps(sp.add(o + b0));
            let v1 = _mm256_loadu_ps(sp.add(o + b1));
            let w = ap.add(kk * M);
            for r in 0..M {
                let av = _mm256_broadcast_ss(&*w.add(r));
                c0[0][r] = _mm256_fmadd_ps(av, v0, c0[0][r]);
                c1[0][r] = _mm256_fmadd_ps(av, v1, c1[0][r]);
            }
            kk += 1;
        }
        let mut t = [[0f32; NR]; MR];
        for r in 0..M {
            let (mut s0, mut s1) = (c0[0][r], c1[0][r]);
            for u in 1..U {
                s0 = _mm256_add_ps(s0, c0[u][r]);
                s1 = _mm256_add_ps(s1, c1[u][r]);
            }
            _mm256_storeu_ps(t[r].as_mut_ptr(), s0);
            _mm256_storeu_ps(t[r].as_mut_ptr().add(HALF), s1);
        }
        t
    }
}

#[cfg(target_arch = "wasm32")]
mod wasm {
    use super::{HALF, MR, NR};
    use crate::kernels::math::madd;
    use core::arch::wasm32::*;

    /// Channels `r0..r0 + M` of a block of `mr` by one half-tile (8 pixels
    /// from `base`): 2·M accumulators, two loads of the input and M splats
    /// of weights for 2·M multiply-adds a k.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn half<const M: usize>(a: &[f32], mr: usize, r0: usize, k: usize, src: &[f32], offsets: &[usize], base: usize,
                                   t: &mut [[f32; NR]; MR], at: usize) {
        let (ap, sp) = (a.as_ptr(), src.as_ptr());
        let mut c = [[f32x4_splat(0.0); 2]; M];
        for (kk, &o) in offsets.iter().enumerate().take(k) {
            // SAFETY (caller): o + base + 8 <= src.len(); kk·mr + r0 + M <= k·mr = a.len().
            let v0 = v128_load(sp.add(o + base) as *const v128);
            let v1 = v128_load(sp.add(o + base + 4) as *const v128);
            for r in 0..M {
                let av = v128_load32_splat(ap.add(kk * mr + r0 + r) as *const u32);
                c[r][0] = madd(av, v0, c[r][0]);
                c[r][1] = madd(av, v1, c[r][1]);
            }
        }
        for r in 0..M {
            v128_store(t[r0 + r].as_mut_ptr().add(at) as *mut v128, c[r][0]);
            v128_store(t[r0 + r].as_mut_ptr().add(at + 4) as *mut v128, c[r][1]);
        }
    }

    /// Channels `r0..r0 + M` of a block of `mr` by the whole tile (both
    /// halves): 4·M accumulators.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn whole<const M: usize>(a: &[f32], mr: usize, r0: usize, k: usize, src: &[f32], offsets: &[usize], b0: usize,
                                    b1: usize, t: &mut [[f32; NR]; MR]) {
        let (ap, sp) = (a.as_ptr(), src.as_ptr());
        let mut c = [[f32x4_splat(0.0); 4]; M];
        for (kk, &o) in offsets.iter().enumerate().take(k) {
            // SAFETY (caller): as in `half`, for both halves.
            let v = [v128_load(sp.add(o + b0) as *const v128), v128_load(sp.add(o + b0 + 4) as *const v128),
                     v128_load(sp.add(o + b1) as *const v128), v128_load(sp.add(o + b1 + 4) as *const v128)];
            for r in 0..M {
                let av = v128_load32_splat(ap.add(kk * mr + r0 + r) as *const u32);
                for q in 0..4 {
                    c[r][q] = madd(av, v[q], c[r][q]);
                }
            }
        }
        for r in 0..M {
            for q in 0..4 {
                v128_store(t[r0 + r].as_mut_ptr().add(4 * q) as *mut v128, c[r][q]);
            }
        }
    }

    /// A block's tile in passes of at most 8 accumulators, which V8 keeps in
    /// registers: 4 channels by each half, then the rest (2 or 1) by the
    /// whole tile; 3 channels by each half. The 12 accumulators of 6
    /// channels by a half it spilled on every k (docs/ARCHITECTURE.md, "The
    /// kernels").
    pub(super) unsafe fn tile(a: &[f32], mr: usize, k: usize, src: &[f32], offsets: &[usize], b0: usize, b1: usize)
                              -> [[f32; NR]; MR] {
        let mut t = [[0f32; NR]; MR];
        if mr == 3 {
            half::<3>(a, 3, 0, k, src, offsets, b0, &mut t, 0);
            half::<3>(a, 3, 0, k, src, offsets, b1, &mut t, HALF);
            return t;
        }
        let mut r0 = 0;
        if mr >= 4 {
            half::<4>(a, mr, 0, k, src, offsets, b0, &mut t, 0);
            half::<4>(a, mr, 0, k, src, offsets, b1, &mut t, HALF);
            r0 = 4;
        }
        match mr - r0 {
            2 => whole::<2>(a, mr, r0, k, src, offsets, b0, b1, &mut t),
            1 => whole::<1>(a, mr, r0, k, src, offsets, b0, b1, &mut t),
            _ => {}
        }
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_cover_every_channel_once_and_none_is_narrower_than_three_past_six() {
        for cout in 1..=64 {
            let b: Vec<_> = blocks(cout).collect();
            let mut next = 0;
            for &(co0, n) in &b {
                assert!(co0 == next && (1..=MR).contains(&n), "{cout}: {b:?}");
                next += n;
            }
            assert_eq!(next, cout, "{cout}: {b:?}");
            if cout > MR {
                assert!(b.iter().all(|&(_, n)| n >= 3), "{cout}: {b:?}");
            }
        }
        assert_eq!(blocks(32).map(|b| b.1).collect::<Vec<_>>(), [6, 6, 6, 6, 4, 4]);
    }

    /// The dispatched tile (AVX2 here, simd128 in wasm) against the plain
    /// loops, on every channel count of a block and odd sums and offsets.
    #[test]
    fn every_tile_width_matches_the_plain_loops() {
        let mut seed = 7u64;
        let mut rand = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        let src: Vec<f32> = (0..600).map(|_| rand()).collect();
        for mr in 1..=MR {
            for k in [1, 2, 5, 9, 27, 31] {
                let a: Vec<f32> = (0..k * mr).map(|_| rand()).collect();
                let offsets: Vec<usize> = (0..k).map(|i| (i * 37) % 500).collect();
                let (b0, b1) = (3, 71);
                let want = tile_plain(&a, mr, k, &src, &offsets, b0, b1);
                let got = tile(&a, mr, k, &src, &offsets, b0, b1);
                for r in 0..mr {
                    for j in 0..NR {
                        assert!((want[r][j] - got[r][j]).abs() < 1e-5, "mr {mr}, k {k}, row {r}, pixel {j}");
                    }
                }
            }
        }
    }
}
