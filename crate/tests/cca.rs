//! Block-wise causal cross-attention against `train/model/stage2/cca.py` (fixture by
//! `python -m train.parity`), and the mask rule as the paper writes it.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::{fixture, max_abs_diff};


use candle_core::{DType, Device, IndexOp, Tensor};
use egopm::model::stage2::cca::{block_mask, CausalCrossAttention};

fn times(t: &Tensor) -> Vec<usize> {
    t.to_dtype(DType::I64).unwrap().to_vec1::<i64>().unwrap().into_iter().map(|v| v as usize).collect()
}

#[test]
fn matches_pytorch() {
    let io = common::tensors("cca_tiny_io.safetensors");
    let bytes = fixture("cca_tiny.safetensors");
    let w = egopm::io::weights::WeightFile::parse(&bytes, "cca_tiny.safetensors", "cca").unwrap();
    let m = CausalCrossAttention::new(16, 12, 2, &w.vars().unwrap()).unwrap();
    let y = m.forward(&io["queries"], &io["tokens"], &times(&io["q_time"]), &times(&io["kv_time"])).unwrap();
    let d = max_abs_diff(&y, &io["out"]);
    assert!(d < 1e-5, "max |plain loops - torch| = {d}");
    let vb = candle_nn::VarBuilder::from_tensors(w.tensors(&Device::Cpu).unwrap(), DType::F32, &Device::Cpu);
    let r = common::reference::cca(&vb, 16, 12, 2, &io["queries"], &io["tokens"], &times(&io["q_time"]), &times(&io["kv_time"]));
    assert!(max_abs_diff(&r, &io["out"]) < 1e-5, "candle's ops against torch");
    // the query at t = 4 has no token at its time or later: only out's bias remains, equal in both rows
    let last = y.i((.., 3)).unwrap().to_vec2::<f32>().unwrap();
    assert_eq!(last[0], last[1]);
}

#[test]
fn each_query_sees_its_own_and_later_time_steps_only() {
    let m = block_mask(&[1, 2, 3], &[1, 1, 2, 2, 3, 3]);
    assert_eq!(m[0], [true; 6]);
    assert_eq!(m[1], [false, false, true, true, true, true]);
    assert_eq!(m[2], [false, false, false, false, true, true]);
}

#[test]
fn tokens_before_the_query_time_do_not_change_its_output() {
    let bytes = fixture("cca_tiny.safetensors");
    let w = egopm::io::weights::WeightFile::parse(&bytes, "cca_tiny.safetensors", "cca").unwrap();
    let m = CausalCrossAttention::new(16, 12, 2, &w.vars().unwrap()).unwrap();
    let q = Tensor::randn(0f32, 1.0, (1, 3, 16), &Device::Cpu).unwrap();
    let a = Tensor::randn(0f32, 1.0, (1, 6, 12), &Device::Cpu).unwrap();
    // change only the t = 1 tokens
    let b = Tensor::cat(&[&Tensor::randn(0f32, 1.0, (1, 2, 12), &Device::Cpu).unwrap(), &a.narrow(1, 2, 4).unwrap()], 1).unwrap();
    let t = [1, 1, 2, 2, 3, 3];
    let ya = m.forward(&q, &a, &[1, 2, 3], &t).unwrap();
    let yb = m.forward(&q, &b, &[1, 2, 3], &t).unwrap();
    let diff = |k: usize| max_abs_diff(&ya.i((0, k)).unwrap(), &yb.i((0, k)).unwrap());
    assert!(diff(0) > 1e-4, "the t=1 query sees the t=1 tokens");
    assert!(diff(1) < 1e-6 && diff(2) < 1e-6, "later queries do not");
    assert!(m.forward(&q, &a, &[1, 2], &t).is_err(), "times must match the queries");
}
