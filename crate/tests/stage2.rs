//! Stage II condition fusion against `train/model/stage2/__init__.py` (fixture by
//! `python -m train.parity`). Tolerance 1e-4.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::{fixture, max_abs_diff};


use candle_core::{DType, IndexOp};
use egopm::model::stage2::{ConditionConfig, Conditioner};
use egopm::io::weights::WeightFile;

#[test]
fn matches_pytorch_and_padding_is_ignored() {
    let bytes = fixture("cond_tiny.safetensors");
    let wf = WeightFile::parse(&bytes, "cond_tiny", "conditioner").unwrap();
    let cfg: ConditionConfig = wf.config("cond_tiny").unwrap();
    let m = Conditioner::new(&cfg, &wf.vars().unwrap()).unwrap();
    let io = common::tensors("cond_tiny_io.safetensors");
    let lens: Vec<i64> = io["narr_len"].to_dtype(DType::I64).unwrap().to_vec1().unwrap();
    for r in 0..2 {
        let narr = io["narr"].i(r).unwrap().narrow(0, 0, lens[r] as usize).unwrap();
        let c = m.forward(&io["vis"].i(r).unwrap(), &io["text"].i(r).unwrap(), &narr, &io["actions"].i(r).unwrap()).unwrap();
        let want = io["out"].i(r).unwrap().unsqueeze(0).unwrap();
        let d = max_abs_diff(&c, &want);
        assert!(d < 1e-4, "row {r}: max |candle - torch| = {d}");
        assert_eq!(c.dims(), [1, 2 * (cfg.states + 1) + cfg.states, cfg.width]);
    }
    let bad = m.forward(&io["vis"].i(0).unwrap(), &io["text"].i(0).unwrap(), &io["narr"].i(0).unwrap(), &io["actions"].i(0).unwrap().narrow(0, 0, 2).unwrap());
    assert!(bad.is_err(), "one action embedding per time step 0..n+1");
}

/// The Table 5 ablation switches (`causal`, `action`) against PyTorch on
/// the same weights and inputs, and both change the output.
#[test]
fn ablations_match_pytorch() {
    let bytes = fixture("cond_tiny.safetensors");
    let wf = WeightFile::parse(&bytes, "cond_tiny", "conditioner").unwrap();
    let base: ConditionConfig = wf.config("cond_tiny").unwrap();
    assert!(base.causal && base.action, "a config without the switches has both on");
    let io = common::tensors("cond_tiny_io.safetensors");
    let want = common::tensors("cond_tiny_ablations.safetensors");
    let lens: Vec<i64> = io["narr_len"].to_dtype(DType::I64).unwrap().to_vec1().unwrap();
    for (name, cfg) in [("no_causal", ConditionConfig { causal: false, ..base.clone() }),
                        ("no_action", ConditionConfig { action: false, ..base.clone() })] {
        let m = Conditioner::new(&cfg, &wf.vars().unwrap()).unwrap();
        for r in 0..2 {
            let narr = io["narr"].i(r).unwrap().narrow(0, 0, lens[r] as usize).unwrap();
            let c = m.forward(&io["vis"].i(r).unwrap(), &io["text"].i(r).unwrap(), &narr, &io["actions"].i(r).unwrap()).unwrap();
            let d = max_abs_diff(&c, &want[name].i(r).unwrap().unsqueeze(0).unwrap());
            assert!(d < 1e-4, "{name} row {r}: max |candle - torch| = {d}");
            let full = io["out"].i(r).unwrap().unsqueeze(0).unwrap();
            assert!(max_abs_diff(&c, &full) > 1e-3, "{name} row {r}: the switch changed nothing");
        }
    }
    let json = serde_json::to_string(&base).unwrap();
    assert!(!json.contains("causal") && !json.contains("action"), "switches that are on are not written: {json}");
    let off = serde_json::to_string(&ConditionConfig { action: false, ..base }).unwrap();
    assert!(off.contains("\"action\":false"), "{off}");
}
