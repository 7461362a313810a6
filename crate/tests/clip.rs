//! Parity of the candle CLIP with the PyTorch one (`train/model/clip.py`) on the
//! fixtures `python -m train.parity` wrote: the "tiny" config with seeded
//! random weights, fixed images and ids, and PyTorch's outputs. Tolerance:
//! 1e-4 absolute (f32, a few thousand accumulations).
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::{fixture, max_abs_diff};

use std::path::Path;

use candle_core::{Device, Tensor};
use egopm::model::clip::{frames_to_tensor, patchify, Clip};

const TOL: f32 = 1e-4;

fn io() -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load_buffer(&fixture("clip_tiny_io.safetensors"), &Device::Cpu).unwrap()
}

#[test]
fn clip_matches_pytorch() {
    let model = Clip::from_bytes(&fixture("clip_tiny.safetensors"), "clip_tiny.safetensors").unwrap();
    let io = io();
    let images = &io["images"];
    let ids = io["ids"].to_dtype(candle_core::DType::U32).unwrap();
    let checks = [
        ("vision_tokens", model.vision.tokens(images).unwrap()),
        ("image_embeds", model.vision.forward(images).unwrap()),
        ("text_tokens", model.text.tokens(&ids).unwrap()),
        ("text_embeds", model.text.forward(&ids).unwrap()),
        ("score", model.score(images, &ids).unwrap()),
    ];
    for (name, ours) in checks {
        let d = max_abs_diff(&ours, &io[name]);
        assert!(d < TOL, "{name}: max |candle - torch| = {d}");
        // and the outputs are not trivially zero
        let mag = io[name].abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(mag > 1e-2, "{name} is ~0");
    }
}

#[test]
fn shapes_and_patch_order() {
    let model = Clip::from_bytes(&fixture("clip_tiny.safetensors"), "x").unwrap();
    let c = &model.cfg;
    let images = Tensor::zeros((5, 3, c.image_size, c.image_size), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert_eq!(model.vision.tokens(&images).unwrap().dims(), [5, c.n_patches() + 1, c.vision_width]);
    // patch k holds pixels of row k / grid, column k % grid; channel-major inside
    let v: Vec<f32> = (0..2 * 2 * 3).map(|i| i as f32).collect(); // (1, 3, 2, 2)
    let t = Tensor::from_vec(v, (1, 3, 2, 2), &Device::Cpu).unwrap();
    let p = patchify(&t, 1).unwrap().to_vec3::<f32>().unwrap();
    assert_eq!(p[0][1], vec![1.0, 5.0, 9.0]); // pixel (0, 1) of the three channels
    assert_eq!(p[0][2], vec![2.0, 6.0, 10.0]); // pixel (1, 0)
}

#[test]
fn frames_convert_and_bad_sizes_are_refused() {
    let f = vec![255u8; 4 * 4 * 3];
    let t = frames_to_tensor(&[&f, &f], 4).unwrap();
    assert_eq!(t.dims(), [2, 3, 4, 4]);
    assert_eq!(t.flatten_all().unwrap().min(0).unwrap().to_scalar::<f32>().unwrap(), 1.0);
    let err = frames_to_tensor(&[&f[..10]], 4).unwrap_err().to_string();
    assert!(err.contains("frame 0 has 10 bytes"), "{err}");
}

#[test]
fn damaged_weight_files_are_refused() {
    let bytes = fixture("clip_tiny.safetensors");
    let mut flipped = bytes.clone();
    let last = flipped.len() - 3;
    flipped[last] ^= 0x40;
    let err = Clip::from_bytes(&flipped, "clip.safetensors").unwrap_err().to_string();
    assert!(err.contains("clip.safetensors") && err.contains("checksum mismatch"), "{err}");
    let err = Clip::from_bytes(&bytes[..bytes.len() / 2], "half.safetensors").unwrap_err().to_string();
    assert!(err.contains("half.safetensors"), "{err}");
    let err = Clip::from_bytes(&fixture("clip_tiny_io.safetensors"), "io.safetensors").unwrap_err().to_string();
    assert!(err.contains("not an egopm weight file"), "{err}");
}

#[test]
fn shipped_clip_recognizes_the_tasks_of_the_subset() {
    // assets/clip.safetensors from `python -m train.model.clip_train --config base`; docs/RESULTS.md has its
    // accuracy on the full test split. On the committed subset (its first two test episodes per task)
    // it must recognize the task from a single frame far above chance (10%).
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let model = Clip::from_bytes(&std::fs::read(root.join("assets/clip.safetensors")).unwrap(), "clip.safetensors").unwrap();
    let tok = egopm::model::tokenizer::TextTokenizer::from_file(root.join("assets/tokenizer.json")).unwrap();
    let ds = egopm::data::Dataset::open(root.join("assets/episodes")).unwrap();
    let zs = egopm::eval::clip_zero_shot(&model, &tok, &ds, "test", |_, _| {}).unwrap();
    assert!(zs.accuracy() > 0.8, "zero-shot accuracy {:.3}\n{zs}", zs.accuracy());
}
