//! The whole prediction (Stage I + Stage II) against `train/pipeline.py` on
//! tiny random models with fixed noise (fixture by `python -m train.parity`):
//! boxes, narration ids, the frames and every step's preview. Tolerance 1e-3
//! on pixels (two stages of f32 work, decoded).
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::fixture;

use egopm::model::stage2::StageTwo;

#[test]
fn matches_pytorch_and_streams_every_step() {
    check_against_pytorch("stage2_tiny.safetensors", "pipeline_tiny_io.safetensors");
}

#[test]
fn a_composite_decoder_draws_over_the_frame_before_as_pytorch_does() {
    // t = 2 over the input's last frame, t = 3 over the drawn t = 2; every preview as well
    check_against_pytorch("stage2_tiny_composite.safetensors", "pipeline_tiny_composite_io.safetensors");
}

#[test]
fn rectified_flow_with_guidance_at_twice_stage_one_size_matches_pytorch() {
    // 128x128 frames drawn (Stage I reads their 2x2 means), flow's Euler steps, guided on the action and the text
    let s2 = StageTwo::from_bytes(&fixture("stage2_tiny_flow.safetensors"), "s2").unwrap();
    assert_eq!((s2.cfg.vae.image_size, s2.cfg.guidance_action, s2.cfg.guidance_text), (128, 2.0, 1.5));
    check_against_pytorch("stage2_tiny_flow.safetensors", "pipeline_tiny_flow_io.safetensors");
}

fn check_against_pytorch(stage2: &str, io: &str) {
    common::pipeline::check_against_pytorch(&fixture("stage1_tiny_cosmo.safetensors"), &fixture(stage2), &common::tensors(io));
}

#[test]
fn seeded_noise_is_standard_normal_and_reproducible() {
    use egopm::diffusion::gaussian_noise;
    let a = gaussian_noise(3, (2, 4, 16, 16)).unwrap();
    let b = gaussian_noise(3, (2, 4, 16, 16)).unwrap();
    let c = gaussian_noise(4, (2, 4, 16, 16)).unwrap();
    let v: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(v, b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    assert_ne!(v, c.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    let n = v.len() as f32;
    let mean = v.iter().sum::<f32>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n;
    assert!(mean.abs() < 0.1 && (var - 1.0).abs() < 0.1, "mean {mean} var {var}");
}

#[test]
fn the_last_prompts_psi_is_kept_and_another_prompt_is_encoded_anew() {
    // the pipeline keeps ψ of the last prompt: predictions after a switch of prompts draw what a fresh
    // pipeline draws for each (text guidance on, so ψ reaches the frames through two passes a step)
    use egopm::pipeline::{Pipeline, Request};
    let tok = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/tokenizer.json")).unwrap();
    let load = || Pipeline::from_bytes(&fixture("stage1_tiny_cosmo.safetensors"), &tok, Some(&fixture("stage2_tiny_flow.safetensors"))).unwrap();
    let p = load();
    let n = p.resolution() as usize;
    let a: Vec<u8> = (0..n * n * 3).map(|i| (i * 7 % 251) as u8).collect();
    let b: Vec<u8> = (0..n * n * 3).map(|i| (i * 13 % 241) as u8).collect();
    let draw = |p: &Pipeline, prompt: &str| p.predict(&Request::new([&a, &b], None, prompt, 3), |_, _, _| Ok(())).unwrap().frames.unwrap();
    let (open, close) = ("open the drawer", "close the door");
    let first = draw(&p, open);
    let other = draw(&p, close);
    assert_eq!(draw(&p, open), first, "the kept ψ draws what encoding it drew");
    assert_eq!(other, draw(&load(), close), "a new prompt is not drawn with the last one's ψ");
    assert_ne!(first, other);
}
