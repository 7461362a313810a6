//! The decoder's last pass, fused: its last convolution's output
//! pixel-shuffled into the frame and mapped from [-1, 1] to [0, 1], and for
//! a composite decoder the mask and the blend over the frame before, each
//! a single pass over the frame (one convolution for the mask).

use super::conv::{conv3, Conv3In, ConvWeights, Sample};
use super::math::sigmoid;

#[inline(always)]
fn unit(v: f32) -> f32 {
    (v.clamp(-1.0, 1.0) + 1.0) * 0.5
}

/// Pixel shuffle by `r`: `y` (c·r², h, w) -> `out` (c, r·h, r·w), each value through `f`.
fn shuffle(y: &[f32], c: usize, r: usize, h: usize, w: usize, out: &mut [f32], f: impl Fn(f32) -> f32) {
    let (oh, ow) = (h * r, w * r);
    assert!(y.len() >= c * r * r * h * w && out.len() == c * oh * ow, "shuffle: bad sizes");
    for ch in 0..c {
        for di in 0..r {
            for dj in 0..r {
                let src = &y[((ch * r + di) * r + dj) * h * w..][..h * w];
                for i in 0..h {
                    let row = &mut out[ch * oh * ow + (i * r + di) * ow..][..ow];
                    for (j, v) in src[i * w..][..w].iter().enumerate() {
                        row[j * r + dj] = f(*v);
                    }
                }
            }
        }
    }
}

/// A decoder's frame: `y` (3·r², h, w) the last convolution's output ->
/// `out` (3, r·h, r·w) in [0, 1] (r = 2 for a pixel-shuffle decoder, else 1).
pub fn frame(y: &[f32], r: usize, h: usize, w: usize, out: &mut [f32]) {
    shuffle(y, 3, r, h, w, out, unit)
}

/// A composite decoder's frame laid over `last` (3, 2h, 2w): `y` (16, h, w)
/// holds 12 colour and 4 mask-logit channels, pixel-shuffled; with d the
/// colours minus `last`, `out` = last + σ(mask([d, |d|]) + logit) · d.
pub fn lay_over(y: &[f32], h: usize, w: usize, last: &[f32], mask: &ConvWeights, out: &mut [f32]) {
    let hw = 4 * h * w;
    assert!(y.len() == 16 * h * w && last.len() == 3 * hw && out.len() == 3 * hw, "lay_over: bad sizes");
    assert!(mask.cin() == 6 && mask.cout() == 1, "lay_over: the mask convolution is 6 -> 1");
    let mut colour = vec![0f32; 3 * hw];
    shuffle(y, 3, 2, h, w, &mut colour, unit);
    let mut logit = vec![0f32; hw];
    shuffle(&y[12 * h * w..], 1, 2, h, w, &mut logit, |v| v);
    let mut d = vec![0f32; 6 * hw];
    let (signed, abs) = d.split_at_mut(3 * hw);
    for (((s, a), c), l) in signed.iter_mut().zip(abs.iter_mut()).zip(&colour).zip(last) {
        *s = c - l;
        *a = s.abs();
    }
    let c = Conv3In { x: &d, cin: 6, h: 2 * h, w: 2 * w, sample: Sample::Same, silu: false, extra_bias: None, add: false };
    // the mask's logits, added to the decoder's own
    conv3(Conv3In { add: true, ..c }, mask, &mut logit);
    for ch in 0..3 {
        let (o, l, dd) = (&mut out[ch * hw..][..hw], &last[ch * hw..][..hw], &d[ch * hw..][..hw]);
        for (((o, l), dd), m) in o.iter_mut().zip(l).zip(dd).zip(&logit) {
            *o = l + sigmoid(*m) * dd;
        }
    }
}
