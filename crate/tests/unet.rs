//! The UNet against `train/model/stage2/unet.py` (fixture by `python -m train.parity`,
//! a tiny config on 8x8 latents). Tolerance 1e-4.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::{fixture, max_abs_diff};


use candle_core::{DType, Device};
use egopm::model::stage2::unet::{Unet, UnetConfig};
use egopm::io::weights::WeightFile;

#[test]
fn matches_pytorch() {
    let bytes = fixture("unet_tiny.safetensors");
    let wf = WeightFile::parse(&bytes, "unet_tiny.safetensors", "unet").unwrap();
    let cfg: UnetConfig = wf.config("unet_tiny").unwrap();
    let m = Unet::new(&cfg, &wf.vars().unwrap()).unwrap();
    let io = common::tensors("unet_tiny_io.safetensors");
    let t: Vec<f32> = io["t"].to_dtype(DType::F32).unwrap().to_vec1().unwrap();
    let y = m.forward(&io["z"], &t, &io["cond"], Some(&io["z_last"]), None).unwrap();
    let d = max_abs_diff(&y, &io["out"]);
    assert!(d < 1e-4, "max |candle - torch| = {d}");
    assert!(m.forward(&io["z"], &t[..1], &io["cond"], Some(&io["z_last"]), None).is_err(), "timesteps must match the batch");
    assert!(m.forward(&io["z"], &t, &io["cond"], None, None).is_err(), "the last latent is required");
}

#[test]
fn box_maps_match_pytorch() {
    use candle_core::Tensor;
    use egopm::model::stage2::unet::box_map;
    let bytes = fixture("unet_maps_tiny.safetensors");
    let wf = WeightFile::parse(&bytes, "unet_maps_tiny.safetensors", "unet").unwrap();
    let cfg: UnetConfig = wf.config("unet_maps_tiny").unwrap();
    assert_eq!(cfg.box_maps, 2);
    let m = Unet::new(&cfg, &wf.vars().unwrap()).unwrap();
    let io = common::tensors("unet_maps_tiny_io.safetensors");
    let acts: Vec<Vec<f32>> = io["actions"].to_vec2().unwrap();
    // rows: batch item 0 = (acts 0, acts 1), item 1 = (acts 2, acts 3)
    let mut v = Vec::new();
    for (a, b) in [(0, 1), (2, 3)] {
        v.extend(box_map(Some(&acts[a]), 8, egopm::model::stage1::N_BOXES));
        v.extend(box_map(Some(&acts[b]), 8, egopm::model::stage1::N_BOXES));
    }
    let maps = Tensor::from_vec(v, (2, 2, 8, 8), &Device::Cpu).unwrap();
    let d = max_abs_diff(&maps, &io["maps"]);
    assert!(d < 1e-6, "box maps: max |rust - torch| = {d}");
    let t: Vec<f32> = io["t"].to_dtype(DType::F32).unwrap().to_vec1().unwrap();
    let y = m.forward(&io["z"], &t, &io["cond"], Some(&io["z_last"]), Some(&maps)).unwrap();
    let d = max_abs_diff(&y, &io["out"]);
    assert!(d < 1e-4, "max |candle - torch| = {d}");
    assert!(m.forward(&io["z"], &t, &io["cond"], Some(&io["z_last"]), None).is_err(), "the maps are required");
    assert_eq!(box_map(None, 4, 2), vec![0.0; 16]);
    assert_eq!(box_map(Some(&[f32::NAN; 15]), 4, 2), vec![0.0; 16], "NaN presence paints nothing");
}

fn random_vb(shapes: &[(&str, Vec<usize>)], seed: u64) -> candle_nn::VarBuilder<'static> {
    let t = shapes.iter().enumerate().map(|(i, (n, s))| (n.to_string(), (common::rand(s, seed + i as u64) * 0.5).unwrap()));
    candle_nn::VarBuilder::from_tensors(t.collect(), DType::F32, &Device::Cpu)
}

#[test]
fn fused_residual_blocks_match_candles_ops() {
    use egopm::model::stage2::unet::ResBlock;
    // (cin, cout, groups, size, batch): with and without the 1x1 skip, odd sizes
    for (cin, cout, g, s, b) in [(8, 8, 4, 6, 1), (6, 12, 3, 5, 2), (24, 12, 4, 1, 1)] {
        let td = 10;
        let shapes = vec![
            ("norm1.weight", vec![cin]), ("norm1.bias", vec![cin]), ("conv1.weight", vec![cout, cin, 3, 3]),
            ("conv1.bias", vec![cout]), ("time.weight", vec![cout, td]), ("time.bias", vec![cout]),
            ("norm2.weight", vec![cout]), ("norm2.bias", vec![cout]), ("conv2.weight", vec![cout, cout, 3, 3]),
            ("conv2.bias", vec![cout]), ("skip.weight", vec![cout, cin, 1, 1]), ("skip.bias", vec![cout]),
        ];
        let vb = random_vb(&shapes, (cin * 100 + cout) as u64);
        let r = ResBlock::new(cin, cout, td, g, &vb.clone().into()).unwrap();
        let x = ((common::rand(&[b, cin, s, s], 7) * 2.0).unwrap() + 0.5).unwrap();
        let temb = common::rand(&[b, td], 8);
        let (fast, reference) = (r.forward(&x, &temb).unwrap(), common::reference::unet_res_block(&vb, cin, cout, td, g, &x, &temb));
        assert_eq!(fast.dims(), [b, cout, s, s]);
        let d = max_abs_diff(&fast, &reference);
        assert!(d < 1e-4, "{cin} -> {cout}, {g} groups, {s}x{s}, batch {b}: {d}");
    }
}
