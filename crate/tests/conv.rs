//! The 3x3 convolution's fast path (`egopm::nn::Conv3`, stride 1: one
//! matmul over a row-copied im2col matrix) against candle's convolution on
//! the same weights: batches, odd and one-pixel sizes, stride 2.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use common::max_abs_diff;
use egopm::nn::Conv3;

fn conv(cin: usize, cout: usize, stride: usize, seed: u64) -> Conv3 {
    let dev = Device::Cpu;
    dev.set_seed(seed).ok();
    let mut t = HashMap::new();
    t.insert("weight".to_string(), Tensor::randn(0f32, 0.2, (cout, cin, 3, 3), &dev).unwrap());
    t.insert("bias".to_string(), Tensor::randn(0f32, 0.2, cout, &dev).unwrap());
    Conv3::new(cin, cout, stride, VarBuilder::from_tensors(t, DType::F32, &dev)).unwrap()
}

#[test]
fn fast_path_matches_candles_convolution() {
    for (n, cin, cout, h, w) in [(1, 4, 8, 16, 16), (2, 10, 64, 16, 16), (1, 32, 12, 32, 32), (3, 3, 5, 7, 5), (1, 2, 3, 1, 1),
                                 (1, 6, 4, 1, 9), (2, 8, 8, 9, 1)] {
        let c = conv(cin, cout, 1, (n * 1000 + cin * 10 + h) as u64);
        let x = Tensor::randn(0f32, 1f32, (n, cin, h, w), &Device::Cpu).unwrap();
        let (fast, reference) = (c.forward(&x).unwrap(), c.reference(&x).unwrap());
        assert_eq!(fast.dims(), [n, cout, h, w]);
        let d = max_abs_diff(&fast, &reference);
        assert!(d < 1e-4, "{n}x{cin}x{h}x{w} -> {cout}: max |fast - candle| = {d}");
    }
}

#[test]
fn the_fused_upsampling_matches_upsampling_first() {
    for (n, cin, cout, h, w) in [(1, 4, 8, 8, 8), (2, 6, 5, 3, 7), (1, 3, 2, 1, 1)] {
        let c = conv(cin, cout, 1, (cin * 7 + h) as u64);
        let x = Tensor::randn(0f32, 1f32, (n, cin, h, w), &Device::Cpu).unwrap();
        let fused = c.forward_upsampled(&x).unwrap();
        let reference = c.reference(&x.upsample_nearest2d(2 * h, 2 * w).unwrap()).unwrap();
        assert_eq!(fused.dims(), [n, cout, 2 * h, 2 * w]);
        let d = max_abs_diff(&fused, &reference);
        assert!(d < 1e-4, "{n}x{cin}x{h}x{w} upsampled -> {cout}: {d}");
    }
}

#[test]
fn stride_two_is_candles() {
    let c = conv(4, 6, 2, 7);
    let x = Tensor::randn(0f32, 1f32, (1, 4, 8, 8), &Device::Cpu).unwrap();
    let y = c.forward(&x).unwrap();
    assert_eq!(y.dims(), [1, 6, 4, 4]);
    assert_eq!(max_abs_diff(&y, &c.reference(&x).unwrap()), 0.0);
}

#[test]
fn a_wrong_channel_count_is_an_error_not_a_panic() {
    let c = conv(4, 6, 1, 3);
    let x = Tensor::randn(0f32, 1f32, (1, 5, 8, 8), &Device::Cpu).unwrap();
    assert!(c.forward(&x).is_err());
}
