//! The UNet against `train/unet.py` (fixture by `python -m train.parity`,
//! a tiny config on 8x8 latents). Tolerance 1e-4.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::{fixture, max_abs_diff};


use candle_core::{DType, Device};
use egopm::unet::{Unet, UnetConfig};
use egopm::weights::WeightFile;

#[test]
fn matches_pytorch() {
    let bytes = fixture("unet_tiny.safetensors");
    let wf = WeightFile::parse(&bytes, "unet_tiny.safetensors", "unet").unwrap();
    let cfg: UnetConfig = wf.config("unet_tiny").unwrap();
    let m = Unet::new(&cfg, wf.var_builder(&Device::Cpu).unwrap()).unwrap();
    let io = common::tensors("unet_tiny_io.safetensors");
    let t: Vec<f32> = io["t"].to_dtype(DType::F32).unwrap().to_vec1().unwrap();
    let y = m.forward(&io["z"], &t, &io["cond"], Some(&io["z_last"])).unwrap();
    let d = max_abs_diff(&y, &io["out"]);
    assert!(d < 1e-4, "max |candle - torch| = {d}");
    assert!(m.forward(&io["z"], &t[..1], &io["cond"], Some(&io["z_last"])).is_err(), "timesteps must match the batch");
    assert!(m.forward(&io["z"], &t, &io["cond"], None).is_err(), "the last latent is required");
}
