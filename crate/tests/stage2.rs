//! Stage II condition fusion against `train/stage2.py` (fixture by
//! `python -m train.parity`). Tolerance 1e-4.

use std::path::Path;

use candle_core::{DType, Device, IndexOp};
use egopm::stage2::{ConditionConfig, Conditioner};
use egopm::weights::WeightFile;

#[test]
fn matches_pytorch_and_padding_is_ignored() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let bytes = std::fs::read(dir.join("cond_tiny.safetensors")).unwrap();
    let wf = WeightFile::parse(&bytes, "cond_tiny", "conditioner").unwrap();
    let cfg: ConditionConfig = wf.config("cond_tiny").unwrap();
    let m = Conditioner::new(&cfg, wf.var_builder(&Device::Cpu).unwrap()).unwrap();
    let io = candle_core::safetensors::load_buffer(&std::fs::read(dir.join("cond_tiny_io.safetensors")).unwrap(), &Device::Cpu).unwrap();
    let lens: Vec<i64> = io["narr_len"].to_dtype(DType::I64).unwrap().to_vec1().unwrap();
    for r in 0..2 {
        let narr = io["narr"].i(r).unwrap().narrow(0, 0, lens[r] as usize).unwrap();
        let c = m.forward(&io["vis"].i(r).unwrap(), &io["text"].i(r).unwrap(), &narr, &io["actions"].i(r).unwrap()).unwrap();
        let want = io["out"].i(r).unwrap().unsqueeze(0).unwrap();
        let d = (&c - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-4, "row {r}: max |candle - torch| = {d}");
        assert_eq!(c.dims(), [1, 2 * (cfg.states + 1) + cfg.states, cfg.width]);
    }
    let bad = m.forward(&io["vis"].i(0).unwrap(), &io["text"].i(0).unwrap(), &io["narr"].i(0).unwrap(), &io["actions"].i(0).unwrap().narrow(0, 0, 2).unwrap());
    assert!(bad.is_err(), "one action embedding per time step 0..n+1");
}
