//! Normalizations over row-major buffers: LayerNorm of rows and GroupNorm
//! of one image (with the SiLU that follows it in the UNet fused).

use super::math::{mean_var, silu};

/// LayerNorm of every row of `x` (rows of `gamma.len()`) into `out`
/// (resized to `x`'s length): the biased variance, then the affine.
pub fn layer_norm(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, out: &mut Vec<f32>) {
    let c = gamma.len();
    out.clear();
    out.resize(x.len(), 0.0);
    for (xr, or) in x.chunks_exact(c).zip(out.chunks_exact_mut(c)) {
        let (mean, var) = mean_var(xr);
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, v), w), b) in or.iter_mut().zip(xr).zip(gamma).zip(beta) {
            *o = (v - mean) * inv * w + b;
        }
    }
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
        let (mean, var) = mean_var(xg);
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
