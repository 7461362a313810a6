//! The kernels against naive loops and libm: the packed matrix product with
//! strides and accumulation on sizes past every tile edge, the fast
//! exponential through SiLU.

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
