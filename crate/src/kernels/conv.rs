//! Convolutions of one image, row-major (c, h, w): the 3x3 one as the
//! weights times the input packed straight into [`gemm`]'s panels (im2col
//! in panel order) with SiLU, a 2x nearest upsampling or stride 2, an extra
//! bias a channel and a residual fused; the 1x1 one as one product.

use super::gemm::{gemm, Packed, NR};
use super::math::silu;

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
#[derive(Debug, Clone, Default)]
pub struct ConvScratch {
    packed: Packed,
    row: Vec<f32>,
    plane: Vec<f32>,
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
