//! Quantized weight files (format 2, `egopm::io::weights::quantize`): every
//! tensor comes back within its block format's rounding, the model built
//! from them runs, and a corrupt, truncated or mislabelled file is a clear
//! error.

mod common;

use candle_core::Device;
use common::{fixture, max_abs_diff};
use egopm::io::weights::{dequantize_file, quantize, Quant, WeightFile, MIN_QUANTIZED};

fn err<T>(r: egopm::Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn quantized_tensors_round_within_their_block_format() {
    let bytes = fixture("stage2_tiny.safetensors");
    let f32_file = WeightFile::parse(&bytes, "stage2_tiny", "stage2").unwrap();
    let want = f32_file.tensors(&Device::Cpu).unwrap();
    for (q, rel, block) in [(Quant::Q8_0, 1.0 / 127.0, 32), (Quant::Q4_0, 1.0 / 7.0, 32), (Quant::F16, 1e-3, 1)] {
        let (qbytes, n) = quantize(&bytes, "stage2_tiny", q, None).unwrap();
        assert!(n > 0, "{q:?}: nothing quantized");
        let wf = WeightFile::parse(&qbytes, "q", "stage2").unwrap();
        assert!(wf.is_quantized());
        assert_eq!(wf.config_json(), f32_file.config_json());
        let got = wf.tensors(&Device::Cpu).unwrap();
        assert_eq!(got.len(), want.len());
        let mut quantized = 0;
        for (k, w) in &want {
            let g = &got[k];
            let d = max_abs_diff(g, w);
            let amax = w.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            if w.elem_count() >= MIN_QUANTIZED && w.elem_count() % block == 0 {
                quantized += 1;
                // a block's step is at most (its max |w|) x rel (half a step of rounding, and the f16 scale's)
                assert!(d <= amax * rel as f32 + 1e-6, "{q:?} {k}: max error {d} for max |w| {amax}");
            } else {
                assert_eq!(d, 0.0, "{k} is small and stays f32");
            }
        }
        assert_eq!(quantized, n);
        if q == Quant::Q8_0 {
            assert!(qbytes.len() * 2 < bytes.len(), "Q8_0 file {} bytes vs f32 {}", qbytes.len(), bytes.len());
        }
    }
}

#[test]
fn a_quantized_model_loads_and_runs_close_to_f32() {
    use candle_core::Tensor;
    let bytes = fixture("stage2_tiny.safetensors");
    let (qbytes, _) = quantize(&bytes, "stage2_tiny", Quant::Q8_0, None).unwrap();
    let a = egopm::model::stage2::StageTwo::from_bytes(&bytes, "f32").unwrap();
    let b = egopm::model::stage2::StageTwo::from_bytes(&qbytes, "q8").unwrap();
    let s = a.cfg.vae.latent_size();
    let c = a.cfg.vae.latent_channels;
    let z = Tensor::randn(0f32, 1f32, (1, c, s, s), &Device::Cpu).unwrap();
    let cond = Tensor::randn(0f32, 1f32, (1, 5, a.cfg.unet.cond_width), &Device::Cpu).unwrap();
    let maps = (a.cfg.unet.box_maps > 0)
        .then(|| Tensor::rand(0f32, 1f32, (1, a.cfg.unet.box_maps, s, s), &Device::Cpu).unwrap());
    let run = |m: &egopm::model::stage2::StageTwo| m.unet.forward(&z, &[500.0], &cond, Some(&z), maps.as_ref()).unwrap();
    let (ya, yb) = (run(&a), run(&b));
    let d = max_abs_diff(&ya, &yb);
    let scale = ya.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(d > 0.0 && d < 0.05 * scale, "UNet outputs differ by {d} (max |output| {scale})");
}

#[test]
fn corrupt_truncated_and_requantized_files_are_refused() {
    let bytes = fixture("stage2_tiny.safetensors");
    let (good, _) = quantize(&bytes, "stage2_tiny", Quant::Q8_0, None).unwrap();
    let mut flipped = good.clone();
    let n = flipped.len();
    flipped[n - 3] ^= 0x10;
    assert!(err(WeightFile::parse(&flipped, "f", "stage2")).contains("checksum"));
    assert!(err(WeightFile::parse(&good[..n / 2], "t", "stage2")).contains("truncated"));
    assert!(err(WeightFile::parse(&good, "k", "stage1")).contains("expected `stage1`"));
    assert!(err(quantize(&good, "again", Quant::Q4_0, None)).contains("already quantized"));
    assert!(err(quantize(&bytes[..100], "short", Quant::Q8_0, None)).contains("short"));
    assert!(Quant::parse("q3").is_err());
}

#[test]
fn the_header_names_its_tokenizer_and_another_is_refused() {
    let bytes = fixture("stage2_tiny.safetensors");
    let (q, _) = quantize(&bytes, "stage2_tiny", Quant::Q8_0, Some(b"the tokenizer")).unwrap();
    let wf = WeightFile::parse(&q, "q", "stage2").unwrap();
    assert_eq!(wf.tokenizer_sha256().map(str::len), Some(64));
    wf.check_tokenizer(b"the tokenizer", "q").unwrap();
    assert!(err(wf.check_tokenizer(b"another tokenizer", "q")).contains("tokenizer.json shipped with them"));
    // files that name none (the f32 teachers) accept any: Stage I checks the vocabulary itself
    WeightFile::parse(&bytes, "f", "stage2").unwrap().check_tokenizer(b"anything", "f").unwrap();
}

#[test]
fn a_quantized_file_dequantizes_to_an_f32_file_of_the_same_tensors() {
    let bytes = fixture("stage2_tiny.safetensors");
    let (q, n) = quantize(&bytes, "stage2_tiny", Quant::Q8_0, Some(b"the tokenizer")).unwrap();
    let (f, m) = dequantize_file(&q, "q").unwrap();
    assert_eq!(m, n);
    let (wq, wf) = (WeightFile::parse(&q, "q", "stage2").unwrap(), WeightFile::parse(&f, "f", "stage2").unwrap());
    assert!(!wf.is_quantized(), "the dequantized file is format 1");
    assert_eq!(wf.config_json(), wq.config_json());
    assert_eq!(wf.tokenizer_sha256(), wq.tokenizer_sha256());
    let (a, b) = (wq.tensors(&Device::Cpu).unwrap(), wf.tensors(&Device::Cpu).unwrap());
    assert_eq!(a.len(), b.len());
    for (k, t) in &a {
        assert_eq!(max_abs_diff(t, &b[k]), 0.0, "{k}: the f32 file holds exactly the dequantized values");
    }
    assert!(err(dequantize_file(&bytes, "f32")).contains("already f32"));
    assert!(err(dequantize_file(&q[..q.len() / 2], "t")).contains("truncated"));
}
