//! Element-wise passes: a branch-free `exp` (so SiLU and softmax
//! vectorize), SiLU, softmax and a dot product with independent sums.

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

/// 1 / (1 + e^-x), on [`exp_approx`] (so a loop of it vectorizes).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_approx(-x))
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
pub fn softmax(row: &mut [f32]) {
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
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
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

/// The mean and the biased variance of `x` (two passes, each with eight
/// independent sums, so they vectorize: a sum in one chain waits on every
/// addition before it). 0 for both when `x` is empty.
pub fn mean_var(x: &[f32]) -> (f32, f32) {
    if x.is_empty() {
        return (0.0, 0.0);
    }
    let n = x.len() as f32;
    let lanes = |f: &dyn Fn(f32) -> f32| {
        let mut acc = [0f32; 8];
        let c = x.chunks_exact(8);
        let tail: f32 = c.remainder().iter().map(|&v| f(v)).sum();
        for v in c {
            for k in 0..8 {
                acc[k] += f(v[k]);
            }
        }
        acc.iter().sum::<f32>() + tail
    };
    let mean = lanes(&|v| v) / n;
    (mean, lanes(&|v| (v - mean) * (v - mean)) / n)
}

/// a·b + c on four lanes: fused (relaxed-simd's, which may round once) in a
/// build that enables it, else a multiply then an add; the wasm tiles' one
/// multiply-add.
#[cfg(target_arch = "wasm32")]
#[inline(always)]
pub fn madd(a: core::arch::wasm32::v128, b: core::arch::wasm32::v128, c: core::arch::wasm32::v128) -> core::arch::wasm32::v128 {
    use core::arch::wasm32::*;
    #[cfg(target_feature = "relaxed-simd")]
    {
        f32x4_relaxed_madd(a, b, c)
    }
    #[cfg(not(target_feature = "relaxed-simd"))]
    {
        f32x4_add(f32x4_mul(a, b), c)
    }
}
