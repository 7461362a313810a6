//! The kernels against naive loops and libm: the packed matrix product with
//! strides and accumulation on sizes past every tile edge, the fast
//! exponential through SiLU, the lane-wise mean and variance of the norms.

mod common;

use common::rand;
use egopm::kernels::{gemm, Packed};

#[test]
fn packed_product_matches_a_naive_one() {
    for (m, k, n) in [(1, 1, 1), (5, 7, 37), (13, 16, 16), (6, 33, 17), (20, 3, 50)] {
        let (lda, ldc) = (k + 3, n + 2);
        let a: Vec<f32> = rand(&[m * lda], 1).to_vec1().unwrap();
        let bm: Vec<f32> = rand(&[k * n], 2).to_vec1().unwrap();
        let bias: Vec<f32> = rand(&[n], 3).to_vec1().unwrap();
        let packed = Packed::new(k, n, |r, c| bm[r * n + c]);
        for add in [false, true] {
            let init: Vec<f32> = rand(&[m * ldc], 4).to_vec1().unwrap();
            let mut c = init.clone();
            gemm(&a, lda, m, &packed, Some(&bias), &mut c, ldc, add);
            for i in 0..m {
                for j in 0..ldc {
                    let got = c[i * ldc + j];
                    if j >= n {
                        assert_eq!(got, init[i * ldc + j], "column {j} past n is left alone");
                        continue;
                    }
                    let want = (0..k).map(|r| a[i * lda + r] * bm[r * n + j]).sum::<f32>() + bias[j]
                        + if add { init[i * ldc + j] } else { 0.0 };
                    assert!((got - want).abs() < 1e-4, "{m}x{k}x{n} add {add} at ({i}, {j}): {got} vs {want}");
                }
            }
        }
    }
}

#[test]
fn the_fast_exponential_is_close_to_libm() {
    // through SiLU: x / (1 + e^-x), over the range activations take and past it
    let xs: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.05).collect();
    let mut got = xs.clone();
    egopm::kernels::silu(&mut got);
    for (x, g) in xs.iter().zip(&got) {
        let want = x / (1.0 + (-x).exp());
        assert!((g - want).abs() <= 1e-6 * want.abs().max(1.0), "silu({x}) = {g}, libm {want}");
    }
}

#[test]
fn the_lane_wise_mean_and_variance_match_a_sum_in_f64() {
    use egopm::kernels::math::mean_var;
    assert_eq!(mean_var(&[]), (0.0, 0.0));
    for n in [1, 3, 7, 8, 9, 17, 768, 1001] {
        // values around an offset, as activations sit (the two passes keep the variance of such data exact)
        let x: Vec<f32> = rand(&[n], n as u64).to_vec1::<f32>().unwrap().iter().map(|v| 3.0 + v).collect();
        let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        let (m, v) = mean_var(&x);
        assert!((m as f64 - mean).abs() < 1e-5 && (v as f64 - var).abs() < 1e-5 * var.max(1.0), "n {n}: {m} {v} vs {mean} {var}");
    }
}
