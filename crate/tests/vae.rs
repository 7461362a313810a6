//! The VAE against `train/model/stage2/vae.py` (fixture by `python -m train.parity`, a
//! tiny config at 16x16). Tolerance 1e-4.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

mod common;
use common::{fixture, max_abs_diff};


use egopm::model::stage2::vae::Vae;

#[test]
fn matches_pytorch() {
    let m = Vae::from_bytes(&fixture("vae_tiny.safetensors"), "vae_tiny.safetensors").unwrap();
    let io = common::tensors("vae_tiny_io.safetensors");
    let (mean, logvar) = m.encoder.forward(&io["x"]).unwrap();
    for (name, ours) in [("mean", mean), ("logvar", logvar), ("encoded", m.encode(&io["x"]).unwrap()), ("decoded", m.decode(&io["z"]).unwrap())] {
        let d = max_abs_diff(&ours, &io[name]);
        assert!(d < 1e-4, "{name}: max |candle - torch| = {d}");
    }
    let c = &m.cfg;
    assert_eq!(m.encode(&io["x"]).unwrap().dims(), [2, c.latent_channels, c.latent_size(), c.latent_size()]);
    let img = m.decode(&io["z"]).unwrap();
    let (lo, hi) = (img.flatten_all().unwrap().min(0).unwrap().to_scalar::<f32>().unwrap(), img.flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap());
    assert!(lo >= 0.0 && hi <= 1.0);
}

#[test]
fn pixel_shuffle_decoder_matches_pytorch() {
    // dec_channels [.., .., 0]: the student's decoder, no full-resolution stage
    let m = Vae::from_bytes(&fixture("vae_tiny_shuffle.safetensors"), "vae_tiny_shuffle.safetensors").unwrap();
    assert_eq!(m.cfg.dec_channels.last(), Some(&0));
    let io = common::tensors("vae_tiny_shuffle_io.safetensors");
    let ours = m.decode(&io["z"]).unwrap();
    assert_eq!(ours.dims(), [2, 3, 16, 16]);
    let d = max_abs_diff(&ours, &io["decoded"]);
    assert!(d < 1e-4, "decoded: max |candle - torch| = {d}");
}

#[test]
fn composite_decoder_matches_pytorch() {
    // the student's composite decoder: its frame laid over a last frame through its mask
    let m = Vae::from_bytes(&fixture("vae_tiny_composite.safetensors"), "vae_tiny_composite.safetensors").unwrap();
    assert!(m.cfg.composite);
    let io = common::tensors("vae_tiny_composite_io.safetensors");
    for (name, ours) in [("decoded", m.decode(&io["z"]).unwrap()), ("composited", m.decode_over(&io["z"], Some((&io["last"], &io["z_last"]))).unwrap())] {
        assert_eq!(ours.dims(), [2, 3, 16, 16]);
        let d = max_abs_diff(&ours, &io[name]);
        assert!(d < 1e-4, "{name}: max |candle - torch| = {d}");
    }
    // a last frame of another size is an error, not a panic
    let small = io["last"].narrow(2, 0, 8).unwrap();
    assert!(m.decode_over(&io["z"], Some((&small, &io["z_last"]))).unwrap_err().to_string().contains("last frame"));
}

#[test]
fn wrong_kind_or_damaged_file_is_an_error() {
    let good = fixture("vae_tiny.safetensors");
    assert!(Vae::from_bytes(&fixture("cca_tiny.safetensors"), "x").unwrap_err().to_string().contains("expected `vae`"));
    assert!(Vae::from_bytes(&good[..100], "x").is_err());
}

#[test]
fn three_downsamplings_match_pytorch() {
    // the 128x128 autoencoder's shape: four widths, 8x down, a pixel-shuffle output
    let m = Vae::from_bytes(&fixture("vae_tiny_deep.safetensors"), "vae_tiny_deep.safetensors").unwrap();
    assert_eq!((m.cfg.levels(), m.cfg.latent_size()), (3, 4));
    let io = common::tensors("vae_tiny_deep_io.safetensors");
    for (name, ours) in [("encoded", m.encode(&io["x"]).unwrap()), ("decoded", m.decode(&io["z"]).unwrap())] {
        assert_eq!(ours.dims(), io[name].dims());
        let d = max_abs_diff(&ours, &io[name]);
        assert!(d < 1e-4, "{name}: max |candle - torch| = {d}");
    }
}

#[test]
fn unshuffled_encoder_matches_pytorch() {
    // the student's encoder: widths [0, 0, ..]: the frame 4x4-unshuffled, no convolution at full or half resolution
    let m = Vae::from_bytes(&fixture("vae_tiny_unshuffle.safetensors"), "vae_tiny_unshuffle.safetensors").unwrap();
    assert_eq!((m.cfg.unshuffled(), m.cfg.levels()), (2, 3));
    let io = common::tensors("vae_tiny_unshuffle_io.safetensors");
    let (mean, logvar) = m.encoder.forward(&io["x"]).unwrap();
    for (name, ours) in [("mean", mean), ("logvar", logvar), ("encoded", m.encode(&io["x"]).unwrap())] {
        assert_eq!(ours.dims(), io[name].dims());
        let d = max_abs_diff(&ours, &io[name]);
        assert!(d < 1e-4, "{name}: max |candle - torch| = {d}");
    }
    // zeros that do not lead are refused with a message
    let mut cfg = m.cfg.clone();
    cfg.enc_channels = vec![6, 0, 6, 10];
    assert!(cfg.validate().unwrap_err().to_string().contains("must lead"));
}
