//! The 3x3 convolution (`egopm::model::layers::Conv3`: register tiles read
//! straight from a padded copy of the input) against candle's convolution
//! on the same weights: batches, odd and one-pixel sizes, every width of a
//! tile's last block, stride 2, the fused upsampling, SiLU, extra bias and
//! residual.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::max_abs_diff;
use egopm::model::layers::{Conv3, Fuse};

fn conv(cin: usize, cout: usize, stride: usize, seed: u64) -> (Conv3, VarBuilder<'static>) {
    let dev = Device::Cpu;
    dev.set_seed(seed).ok();
    let mut t = HashMap::new();
    t.insert("weight".to_string(), Tensor::randn(0f32, 0.2, (cout, cin, 3, 3), &dev).unwrap());
    t.insert("bias".to_string(), Tensor::randn(0f32, 0.2, cout, &dev).unwrap());
    let vb = VarBuilder::from_tensors(t, DType::F32, &dev);
    (Conv3::new(cin, cout, stride, &vb.clone().into()).unwrap(), vb)
}

#[test]
fn fast_path_matches_candles_convolution() {
    for (n, cin, cout, h, w) in [(1, 4, 8, 16, 16), (2, 10, 64, 16, 16), (1, 32, 12, 32, 32), (3, 3, 5, 7, 5), (1, 2, 3, 1, 1),
                                 (1, 6, 4, 1, 9), (2, 8, 8, 9, 1), (1, 8, 5, 7, 9), (2, 12, 7, 5, 6), (1, 9, 13, 4, 4),
                                 (1, 48, 48, 8, 8), (1, 16, 1, 11, 4)] {
        let (c, vb) = conv(cin, cout, 1, (n * 1000 + cin * 10 + h) as u64);
        let x = Tensor::randn(0f32, 1f32, (n, cin, h, w), &Device::Cpu).unwrap();
        let (fast, reference) = (c.forward(&x).unwrap(), common::reference::conv3(&vb, cin, cout, 1, &x));
        assert_eq!(fast.dims(), [n, cout, h, w]);
        let d = max_abs_diff(&fast, &reference);
        assert!(d < 1e-4, "{n}x{cin}x{h}x{w} -> {cout}: max |fast - candle| = {d}");
    }
}

#[test]
fn the_fused_upsampling_matches_upsampling_first() {
    for (n, cin, cout, h, w) in [(1, 4, 8, 8, 8), (2, 6, 5, 3, 7), (1, 3, 2, 1, 1), (1, 8, 6, 3, 5), (2, 32, 16, 16, 16)] {
        let (c, vb) = conv(cin, cout, 1, (cin * 7 + h) as u64);
        let x = Tensor::randn(0f32, 1f32, (n, cin, h, w), &Device::Cpu).unwrap();
        let fused = c.forward_fused(&x, true, Fuse::default()).unwrap();
        let reference = common::reference::conv3(&vb, cin, cout, 1, &x.upsample_nearest2d(2 * h, 2 * w).unwrap());
        assert_eq!(fused.dims(), [n, cout, 2 * h, 2 * w]);
        let d = max_abs_diff(&fused, &reference);
        assert!(d < 1e-4, "{n}x{cin}x{h}x{w} upsampled -> {cout}: {d}");
    }
}

#[test]
fn stride_two_matches_candles_convolution() {
    for (n, cin, cout, h, w) in [(1, 4, 6, 8, 8), (1, 24, 24, 16, 16), (2, 3, 5, 7, 9), (1, 2, 3, 1, 1), (1, 5, 4, 2, 3)] {
        let (c, vb) = conv(cin, cout, 2, (cin * 13 + h) as u64);
        let x = Tensor::randn(0f32, 1f32, (n, cin, h, w), &Device::Cpu).unwrap();
        let (fast, reference) = (c.forward(&x).unwrap(), common::reference::conv3(&vb, cin, cout, 2, &x));
        assert_eq!(fast.dims(), reference.dims(), "{n}x{cin}x{h}x{w} stride 2");
        let d = max_abs_diff(&fast, &reference);
        assert!(d < 1e-4, "{n}x{cin}x{h}x{w} stride 2 -> {cout}: {d}");
    }
}

#[test]
fn the_fused_silu_bias_and_residual_match_candles_ops() {
    for (stride, up, (n, cin, cout, h, w)) in [(1, false, (2, 6, 8, 9, 7)), (1, true, (1, 4, 5, 4, 3)), (2, false, (2, 5, 3, 8, 5)),
                                               (1, false, (2, 9, 7, 7, 5)), (1, true, (1, 10, 3, 3, 4))] {
        let (c, vb) = conv(cin, cout, stride, (cin * 31 + h) as u64);
        let x = Tensor::randn(0f32, 1f32, (n, cin, h, w), &Device::Cpu).unwrap();
        let extra = Tensor::randn(0f32, 1f32, (n, cout), &Device::Cpu).unwrap();
        let xs = x.silu().unwrap();
        let xs = if up { xs.upsample_nearest2d(2 * h, 2 * w).unwrap() } else { xs };
        let plain = common::reference::conv3(&vb, cin, cout, stride, &xs);
        let residual = Tensor::randn(0f32, 1f32, plain.dims(), &Device::Cpu).unwrap();
        let want = (plain.broadcast_add(&extra.unsqueeze(2).unwrap().unsqueeze(3).unwrap()).unwrap() + &residual).unwrap();
        let fuse = Fuse { silu: true, extra_bias: Some(&extra), residual: Some(&residual) };
        let got = c.forward_fused(&x, up, fuse).unwrap();
        let d = max_abs_diff(&got, &want);
        assert!(d < 1e-4, "stride {stride}, upsampled {up}, {n}x{cin}x{h}x{w}: {d}");
        let bad = Tensor::zeros((n, cout + 1), DType::F32, &Device::Cpu).unwrap();
        assert!(c.forward_fused(&x, up, Fuse { extra_bias: Some(&bad), ..Fuse::default() }).is_err());
        assert!(c.forward_fused(&x, up, Fuse { residual: Some(&bad), ..Fuse::default() }).is_err());
    }
}

#[test]
fn a_wrong_channel_count_is_an_error_not_a_panic() {
    let (c, _) = conv(4, 6, 1, 3);
    let x = Tensor::randn(0f32, 1f32, (1, 5, 8, 8), &Device::Cpu).unwrap();
    assert!(c.forward(&x).is_err());
}
