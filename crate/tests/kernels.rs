//! The kernels against naive loops and libm: the packed matrix product and
//! the convolutions on sizes past every tile edge (`common/kernel_cases.rs`,
//! which `tests/wasm.rs` runs in the browser too), the fast exponential
//! through SiLU, the lane-wise mean and variance of the norms.

mod common;
#[path = "common/kernel_cases.rs"]
mod kernel_cases;

use common::rand;

#[test]
fn packed_product_matches_plain_loops() {
    kernel_cases::packed_product_matches_plain_loops();
}

#[test]
fn convolutions_match_plain_loops() {
    kernel_cases::convolutions_match_plain_loops();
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
