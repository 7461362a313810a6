//! The whole prediction (Stage I + Stage II) against `train/pipeline.py` on
//! tiny random models with fixed noise (fixture by `python -m train.parity`):
//! boxes, narration ids, the frames and every step's preview. Tolerance 1e-3
//! on pixels (two stages of f32 work, decoded).
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::{fixture, max_abs_diff};


use candle_core::{DType, IndexOp};
use egopm::pipeline::{Denoising, Event, Frames, Run, RunSpec};
use egopm::model::stage1::{first_box, Action, StageOne};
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
    let s1 = StageOne::from_bytes(&fixture("stage1_tiny_cosmo.safetensors"), "s1").unwrap();
    let s2 = StageTwo::from_bytes(&fixture(stage2), "s2").unwrap();
    let io = common::tensors(io);
    let b = io["boxes"].to_vec2::<f32>().unwrap();
    let actions = [0, 1].map(|k| Action { boxes: vec![[b[k][0], b[k][1], b[k][2], b[k][3]]], robot_state: None });
    let prompt: Vec<u32> = io["prompt"].to_dtype(DType::I64).unwrap().to_vec1::<i64>().unwrap().into_iter().map(|v| v as u32).collect();
    let text_ids = io["text_ids"].to_dtype(DType::U32).unwrap();
    let mut previews = Vec::new();
    let (steps, strength) = (s2.cfg.steps, s2.cfg.strength);
    let guidance = [s2.cfg.guidance_action, s2.cfg.guidance_text];
    let stage2 = Denoising { text_ids, noise: io["noise"].clone(), steps, strength, previews: true, guidance };
    let spec = RunSpec { frames: Frames::Images(io["images"].clone()), actions: Some(actions), first_masked: false, prompt_ids: prompt,
                         stage2: Some(stage2), sampling: egopm::model::stage1::Sampling::Greedy, states: 2 };
    let mut run = Run::new(&s1, Some(&s2), spec).unwrap();
    while let Some(ev) = run.next(&s1, Some(&s2)).unwrap() {
        if let Event::Step { frame, index, preview: Some(p), .. } = ev {
            previews.push((frame, index, p));
        }
    }
    let r = run.finish().unwrap();
    let frames = r.frames.clone().unwrap();
    let want_boxes = io["pred_boxes"].to_vec2::<f32>().unwrap();
    let want_narr = io["pred_narr"].to_dtype(DType::I64).unwrap().to_vec2::<i64>().unwrap();
    for k in 0..2 {
        let got = first_box(&r.steps[k].action);
        assert!(got.iter().zip(&want_boxes[k]).all(|(a, b)| (a - b).abs() < 1e-4), "t={} box {got:?} vs {:?}", k + 2, want_boxes[k]);
        let narr: Vec<u32> = want_narr[k].iter().filter(|&&v| v >= 0).map(|&v| v as u32).collect();
        assert_eq!(r.steps[k].narration_ids, narr);
    }
    let d = max_abs_diff(&frames, &io["frames"]);
    assert!(d < 1e-3, "frames differ by {d}");
    assert_eq!(previews.len(), 2 * egopm::pipeline::scheduler_steps(steps, strength));
    for (i, (f, _, p)) in previews.iter().enumerate() {
        let d = max_abs_diff(p, &io["previews"].i(i).unwrap().unsqueeze(0).unwrap());
        assert!(d < 1e-3, "preview {i} (frame {f}) differs by {d}");
    }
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
