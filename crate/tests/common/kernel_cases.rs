//! The kernels' dispatched tiles (AVX2 natively, simd128 or relaxed-simd
//! in wasm) against plain loops written here, on sizes past every tile
//! edge: the packed product (rows 1..=13 for every row tile and remainder,
//! strides, bias, accumulation) and the 3x3 and 1x1 convolutions (every
//! output-channel count of a block and past it, odd and one-pixel images,
//! each sampling, SiLU, extra bias, residual). Run by `tests/kernels.rs`
//! natively and by `tests/wasm.rs` in the browser. No candle, so the same
//! file builds for both.
#![allow(dead_code)]

use egopm::kernels::{conv1, conv3, gemm, Conv3In, ConvWeights, Packed, Sample};

/// Uniform in [-0.5, 0.5), a fixed sequence per seed.
pub fn uniform(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect()
}

fn close(got: f32, want: f32, what: &str) {
    assert!((got - want).abs() <= 1e-4 * want.abs().max(1.0), "{what}: {got} vs {want}");
}

pub fn packed_product_matches_plain_loops() {
    let mut cases: Vec<(usize, usize, usize)> = (1..=13).map(|m| (m, 37, 40)).collect();
    cases.extend([(1, 1, 1), (5, 7, 37), (13, 16, 16), (6, 33, 17), (20, 3, 50), (9, 128, 8), (3, 2, 9), (8, 64, 24), (5, 0, 9)]);
    for (m, k, n) in cases {
        let (lda, ldc) = (k + 3, n + 2);
        let a = uniform(m * lda, 1 + m as u64);
        let bm = uniform(k * n, 2 + k as u64);
        let bias = uniform(n, 3);
        let packed = Packed::new(k, n, |r, c| bm[r * n + c]);
        for add in [false, true] {
            let init = uniform(m * ldc, 4);
            let mut c = init.clone();
            gemm(&a, lda, m, &packed, Some(&bias), &mut c, ldc, add);
            for i in 0..m {
                for j in 0..ldc {
                    let got = c[i * ldc + j];
                    if j >= n {
                        assert_eq!(got, init[i * ldc + j], "{m}x{k}x{n}: column {j} past n is left alone");
                        continue;
                    }
                    let want = (0..k).map(|r| a[i * lda + r] * bm[r * n + j]).sum::<f32>() + bias[j]
                        + if add { init[i * ldc + j] } else { 0.0 };
                    close(got, want, &format!("{m}x{k}x{n} add {add} at ({i}, {j})"));
                }
            }
        }
    }
}

fn silu(v: f32) -> f32 {
    v / (1.0 + (-v).exp())
}

/// The plain 3x3 convolution, zero padding 1, of (cin, h, w) sampled as `sample`.
#[allow(clippy::too_many_arguments)]
fn conv3_plain(x: &[f32], cin: usize, h: usize, w: usize, sample: Sample, act: bool, weight: &[f32], bias: &[f32],
               extra: Option<&[f32]>) -> Vec<f32> {
    let cout = bias.len();
    // the sampled input: upsampled first for Up; for Down the output reads every second pixel
    let (sh, sw, stride) = match sample {
        Sample::Up => (2 * h, 2 * w, 1),
        Sample::Same => (h, w, 1),
        Sample::Down => (h, w, 2),
    };
    let at = |ci: usize, y: usize, xx: usize| {
        let (y, xx) = if sample == Sample::Up { (y / 2, xx / 2) } else { (y, xx) };
        let v = x[(ci * h + y) * w + xx];
        if act { silu(v) } else { v }
    };
    let (oh, ow) = sample.out_size(h, w);
    let mut out = vec![0f32; cout * oh * ow];
    for co in 0..cout {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut s = bias[co] + extra.map_or(0.0, |e| e[co]);
                for ci in 0..cin {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (iy, ix) = ((oy * stride + ky) as isize - 1, (ox * stride + kx) as isize - 1);
                            if iy < 0 || ix < 0 || iy >= sh as isize || ix >= sw as isize {
                                continue;
                            }
                            s += weight[((co * cin + ci) * 3 + ky) * 3 + kx] * at(ci, iy as usize, ix as usize);
                        }
                    }
                }
                out[(co * oh + oy) * ow + ox] = s;
            }
        }
    }
    out
}

pub fn convolutions_match_plain_loops() {
    let mut cases = vec![];
    for cout in 1..=13 {
        cases.push((3, cout, 5, 7));
    }
    // wide channels on odd sizes
    cases.extend([(1, 1, 1, 1), (2, 6, 1, 9), (8, 8, 9, 1), (32, 16, 8, 8), (6, 1, 12, 12), (5, 19, 4, 17), (16, 9, 7, 5),
                  (24, 13, 3, 9), (17, 8, 2, 2), (16, 8, 1, 5), (32, 32, 16, 16)]);
    for (n, &(cin, cout, h, w)) in cases.iter().enumerate() {
        let weight = uniform(cout * cin * 9, 10 + n as u64);
        let bias = uniform(cout, 20 + n as u64);
        let extra = uniform(cout, 30 + n as u64);
        let x = uniform(cin * h * w, 40 + n as u64);
        let wt = ConvWeights::new(&weight, &bias, cin, 9);
        for sample in [Sample::Same, Sample::Up, Sample::Down] {
            for (act, with_extra, add) in [(false, false, false), (true, true, true)] {
                let (oh, ow) = sample.out_size(h, w);
                let extra = with_extra.then_some(&extra[..]);
                let mut want = conv3_plain(&x, cin, h, w, sample, act, &weight, &bias, extra);
                let init = uniform(cout * oh * ow, 50);
                // NaN where the kernel must write: a value it leaves alone fails
                let mut got = if add { init.clone() } else { vec![f32::NAN; cout * oh * ow] };
                if add {
                    want.iter_mut().zip(&init).for_each(|(v, i)| *v += i);
                }
                conv3(Conv3In { x: &x, cin, h, w, sample, silu: act, extra_bias: extra, add }, &wt, &mut got);
                for (i, (g, v)) in got.iter().zip(&want).enumerate() {
                    close(*g, *v, &format!("conv3 {cin}x{h}x{w} -> {cout} {sample:?} silu {act} add {add}, value {i}"));
                }
            }
        }
        // the 1x1 convolution on the same sizes
        let w1 = uniform(cout * cin, 60 + n as u64);
        let wt1 = ConvWeights::new(&w1, &bias, cin, 1);
        let hw = h * w;
        for add in [false, true] {
            let init = uniform(cout * hw, 70);
            let mut got = if add { init.clone() } else { vec![f32::NAN; cout * hw] };
            conv1(&x, hw, &wt1, &mut got, add);
            for co in 0..cout {
                for p in 0..hw {
                    let want = bias[co] + (0..cin).map(|ci| w1[co * cin + ci] * x[ci * hw + p]).sum::<f32>()
                        + if add { init[co * hw + p] } else { 0.0 };
                    close(got[co * hw + p], want, &format!("conv1 {cin}x{hw} -> {cout} add {add} at ({co}, {p})"));
                }
            }
        }
    }
}
