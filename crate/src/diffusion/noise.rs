//! The starting noise of a denoising run.

use candle_core::{Device, Tensor};

use crate::error::Result;
use crate::rng::SplitMix64;

/// Standard normal noise from a seed (SplitMix64 and Box-Muller), the same
/// on every platform, so a seed names one prediction natively and in wasm.
pub fn gaussian_noise(seed: u64, shape: (usize, usize, usize, usize)) -> Result<Tensor> {
    let n = shape.0 * shape.1 * shape.2 * shape.3;
    let mut rng = SplitMix64::new(seed ^ 0x5DEE_CE66_D1CE_4E5B);
    let mut v = Vec::with_capacity(n + 1);
    while v.len() < n {
        let (u1, u2) = (rng.next_open_f64(), rng.next_open_f64());
        let r = (-2.0 * u1.ln()).sqrt();
        v.push((r * (std::f64::consts::TAU * u2).cos()) as f32);
        v.push((r * (std::f64::consts::TAU * u2).sin()) as f32);
    }
    v.truncate(n);
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}
