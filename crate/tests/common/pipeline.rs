//! The whole prediction (Stage I + Stage II) on tiny random models with
//! fixed noise against `train/pipeline.py`'s outputs (fixture by `python -m
//! train.parity`): boxes, narration ids, the frames and every step's
//! preview, tolerance 1e-3 on pixels. Shared by the native test
//! (`tests/pipeline.rs`) and the browser's (`tests/wasm.rs`, which includes
//! this file alone: no files are read here).
#![allow(dead_code)]

use std::collections::HashMap;

use candle_core::{DType, IndexOp, Tensor};
use egopm::model::stage1::{first_box, Action, StageOne};
use egopm::model::stage2::StageTwo;
use egopm::pipeline::{Denoising, Event, Frames, Run, RunSpec};

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

pub fn check_against_pytorch(stage1: &[u8], stage2: &[u8], io: &HashMap<String, Tensor>) {
    let s1 = StageOne::from_bytes(stage1, "s1").unwrap();
    let s2 = StageTwo::from_bytes(stage2, "s2").unwrap();
    let b = io["boxes"].to_vec2::<f32>().unwrap();
    let actions = [0, 1].map(|k| Action { boxes: vec![[b[k][0], b[k][1], b[k][2], b[k][3]]], robot_state: None });
    let prompt: Vec<u32> = io["prompt"].to_dtype(DType::I64).unwrap().to_vec1::<i64>().unwrap().into_iter().map(|v| v as u32).collect();
    let text_ids = io["text_ids"].to_dtype(DType::U32).unwrap();
    let mut previews = Vec::new();
    let (steps, strength) = (s2.cfg.steps, s2.cfg.strength);
    let guidance = [s2.cfg.guidance_action, s2.cfg.guidance_text];
    let stage2 = Denoising { text_ids, psi: None, noise: io["noise"].clone(), steps, strength, previews: true, guidance };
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

