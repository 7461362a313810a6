//! The DDPM/DDIM scheduler against `train/diffusion/scheduler.py` (fixture written by
//! `python -m train.parity`): schedules, timesteps, noising and DDIM steps
//! for ε-, v- and x0 ("sample") prediction, and rectified flow's Euler steps. Tolerance 1e-5.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::max_abs_diff;


use candle_core::{Device, IndexOp, Tensor};
use egopm::diffusion::scheduler::{BetaSchedule, Prediction, Scheduler, SchedulerConfig};

fn io() -> std::collections::HashMap<String, Tensor> {
    common::tensors("scheduler_io.safetensors")
}

#[test]
fn matches_pytorch() {
    let io = io();
    let (x, out, noise) = (&io["x"], &io["out"], &io["noise"]);
    for (pred, pn) in [(Prediction::Epsilon, "epsilon"), (Prediction::V, "v"), (Prediction::Sample, "sample")] {
        for (sched, sn) in [(BetaSchedule::ScaledLinear, "scaled_linear"), (BetaSchedule::Linear, "linear")] {
            let k = format!("{pn}.{sn}");
            let mut s = Scheduler::new(SchedulerConfig { prediction: pred, beta_schedule: sched, ..Default::default() }).unwrap();
            let ac: Vec<f32> = io[&format!("{k}.alphas_cumprod")].to_vec1().unwrap();
            for t in [0, 1, 500, 999] {
                assert!((s.alpha_bar(t).unwrap() as f32 - ac[t]).abs() < 1e-6, "{k} ᾱ_{t}");
            }
            let ts: Vec<f64> = s.set_timesteps(8, 0.6).unwrap().to_vec();
            let want: Vec<i64> = io[&format!("{k}.timesteps")].to_vec1().unwrap();
            assert_eq!(ts.iter().map(|&t| t as i64).collect::<Vec<_>>(), want, "{k} timesteps");
            let (prev, x0) = s.step(out, ts[1], x).unwrap();
            assert!(max_abs_diff(&prev, &io[&format!("{k}.prev")]) < 1e-5, "{k} prev");
            assert!(max_abs_diff(&x0, &io[&format!("{k}.x0")]) < 1e-5, "{k} x0");
            let (last, _) = s.step(out, *ts.last().unwrap(), x).unwrap();
            assert!(max_abs_diff(&last, &io[&format!("{k}.last")]) < 1e-5, "{k} last step");
            let noised = s.add_noise(&x.i(0).unwrap(), &noise.i(0).unwrap(), ts[0]).unwrap();
            assert!(max_abs_diff(&noised, &io[&format!("{k}.noised")].i(0).unwrap()) < 1e-5, "{k} add_noise");
        }
    }
}

#[test]
fn one_step_starts_from_pure_noise_and_bad_calls_are_errors() {
    let mut s = Scheduler::new(SchedulerConfig::default()).unwrap();
    assert_eq!(s.set_timesteps(1, 1.0).unwrap(), [999.0]);
    assert_eq!(s.set_timesteps(4, 1.0).unwrap(), [999.0, 749.0, 499.0, 249.0]);
    assert_eq!(s.set_timesteps(4, 0.5).unwrap(), [499.0, 249.0]);
    assert!(s.set_timesteps(0, 1.0).is_err() && s.set_timesteps(4, 0.0).is_err() && s.set_timesteps(2000, 1.0).is_err());
    let x = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(s.step(&x, 123.0, &x).unwrap_err().to_string().contains("not in the schedule"));
    assert!(Scheduler::new(SchedulerConfig { beta_start: 0.5, beta_end: 0.1, ..Default::default() }).is_err());
    // ε-prediction with the true noise recovers x0 exactly
    let x0 = Tensor::new(&[0.3f32, -0.7, 1.2], &Device::Cpu).unwrap();
    let eps = Tensor::new(&[1.0f32, 0.5, -2.0], &Device::Cpu).unwrap();
    let xt = s.add_noise(&x0, &eps, 499.0).unwrap();
    let (_, rec) = s.step(&eps, 499.0, &xt).unwrap();
    assert!(max_abs_diff(&rec, &x0) < 1e-5);
}

#[test]
fn flow_matches_pytorch() {
    let (io, fl) = (io(), common::tensors("scheduler_flow_io.safetensors"));
    let (x, out, noise) = (&io["x"], &io["out"], &io["noise"]);
    for shift in [1.0, 3.0] {
        for strength in [1.0, 0.6] {
            let k = format!("flow.{shift:?}.{strength:?}");
            let mut s = Scheduler::new(SchedulerConfig { prediction: Prediction::Flow, shift, ..Default::default() }).unwrap();
            let ts = s.set_timesteps(8, strength).unwrap().to_vec();
            let want: Vec<f64> = fl[&format!("{k}.timesteps")].to_vec1().unwrap();
            assert!(ts.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-9) && ts.len() == 8, "{k} times {ts:?} {want:?}");
            let (prev, x0) = s.step(out, ts[1], x).unwrap();
            assert!(max_abs_diff(&prev, &fl[&format!("{k}.prev")]) < 1e-5, "{k} prev");
            assert!(max_abs_diff(&x0, &fl[&format!("{k}.x0")]) < 1e-5, "{k} x0");
            let (last, _) = s.step(out, ts[7], x).unwrap();
            assert!(max_abs_diff(&last, &fl[&format!("{k}.last")]) < 1e-5, "{k} last step (to σ = 0: x̂0)");
            let noised = s.add_noise(&x.i(0).unwrap(), &noise.i(0).unwrap(), ts[0]).unwrap();
            assert!(max_abs_diff(&noised, &fl[&format!("{k}.noised")].i(0).unwrap()) < 1e-5, "{k} add_noise");
        }
    }
    // the true velocity recovers x0 in one step from pure noise, and a past-the-end time is an error
    let mut s = Scheduler::new(SchedulerConfig { prediction: Prediction::Flow, ..Default::default() }).unwrap();
    let t0 = s.set_timesteps(1, 1.0).unwrap()[0];
    assert_eq!(t0, 1000.0);
    let x0 = Tensor::new(&[0.3f32, -0.7, 1.2], &Device::Cpu).unwrap();
    let eps = Tensor::new(&[1.0f32, 0.5, -2.0], &Device::Cpu).unwrap();
    let xt = s.add_noise(&x0, &eps, t0).unwrap();
    let (end, rec) = s.step(&(&eps - &x0).unwrap(), t0, &xt).unwrap();
    assert!(max_abs_diff(&rec, &x0) < 1e-6 && max_abs_diff(&end, &x0) < 1e-6);
    assert!(s.add_noise(&x0, &eps, 1500.0).is_err());
    assert!(Scheduler::new(SchedulerConfig { prediction: Prediction::Flow, shift: 0.0, ..Default::default() }).is_err());
}
