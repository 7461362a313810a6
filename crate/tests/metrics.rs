//! Frame metrics: PSNR and SSIM against `train/model/stage2/vae_train.py` (fixture by
//! `python -m train.parity`), the others by hand.
#![cfg(not(target_arch = "wasm32"))] // native: files, processes, the dataset

use std::path::Path;

use egopm::eval::metrics::{box_mask, frechet_distance, mean_gradient, psnr, sharpness_ratio, ssim};

#[test]
fn psnr_and_ssim_match_pytorch() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/metrics_cases.json");
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
    let img = |k: &str| -> Vec<u8> { j[k].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u8).collect() };
    let (a, b) = (img("a"), img("b"));
    assert!((psnr(&a, &b, 16, None).unwrap() - j["psnr"].as_f64().unwrap()).abs() < 1e-4);
    assert!((ssim(&a, &b, 16, None).unwrap() - j["ssim"].as_f64().unwrap()).abs() < 1e-4);
    assert!((ssim(&a, &a, 16, None).unwrap() - 1.0).abs() < 1e-9);
}

#[test]
fn regions_gradients_and_frechet_by_hand() {
    let m = box_mask(&[[0.25, 0.25, 0.5, 0.5]], 8, 0.0);
    assert_eq!(m.iter().filter(|&&x| x).count(), 4); // pixels 2..4 x 2..4
    assert!(m[2 * 8 + 2] && m[3 * 8 + 3] && !m[4 * 8 + 4]);
    // an error of 255/10 on every channel inside the region only
    let a = vec![100u8; 8 * 8 * 3];
    let mut b = a.clone();
    for p in (0..64).filter(|&p| m[p]) {
        for c in 0..3 {
            b[3 * p + c] = 100 + 25;
        }
    }
    let inside = psnr(&a, &b, 8, Some(&m)).unwrap();
    assert!((inside - 20.0 * (255.0f64 / 25.0).log10()).abs() < 1e-9);
    assert!(psnr(&a, &b, 8, None).unwrap() > inside);
    assert!(psnr(&a, &b, 8, Some(&vec![false; 64])).is_err());
    // a checkerboard has gradient 1; a flat frame 0; the ratio of a half-contrast board is 0.5
    let board: Vec<u8> = (0..64).flat_map(|p| [if (p % 8 + p / 8) % 2 == 0 { 255 } else { 0 }; 3]).collect();
    assert!((mean_gradient(&board, 8, None).unwrap() - 1.0).abs() < 1e-12);
    let half: Vec<u8> = board.iter().map(|&v| if v == 255 { 191 } else { 64 }).collect();
    assert!((sharpness_ratio(&half, &board, 8, None).unwrap() - 127.0 / 255.0).abs() < 1e-9);
    assert!(sharpness_ratio(&board, &a, 8, None).is_err(), "flat truth");
    // Fréchet distance: 0 for the same set, |Δμ|² for a shifted one
    let x: Vec<Vec<f32>> = (0..50).map(|i| vec![(i as f32 * 0.37).sin(), (i as f32 * 0.11).cos(), i as f32 * 0.01]).collect();
    let y: Vec<Vec<f32>> = x.iter().map(|r| r.iter().map(|v| v + 2.0).collect()).collect();
    assert!(frechet_distance(&x, &x).unwrap().abs() < 1e-6);
    assert!((frechet_distance(&x, &y).unwrap() - 12.0).abs() < 1e-4);
    assert!(frechet_distance(&x[..1], &x).is_err());
}
