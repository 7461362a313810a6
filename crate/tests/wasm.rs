//! In the browser (`wasm-pack test --headless --chrome crate --test wasm`):
//! the shipped model (the quantized student, `assets/student/`) loads from bytes and predicts, through the same session
//! the worker runs, what the native build predicts on the same input
//! (`tests/fixtures/web_native_push.json`, kept current by
//! `tests/session.rs`): boxes within 1e-3, the same narration, the drawn
//! frames exact or at least 40 dB PSNR against the native ones. Prints the
//! per-stage wasm timings.
#![cfg(target_arch = "wasm32")]

#[path = "common/kernel_cases.rs"]
mod kernel_cases;
#[path = "common/pipeline.rs"]
mod pipeline_check;

use egopm::web::protocol::{FrameInput, Request, Response};
use egopm::web::session::Session;
use wasm_bindgen_test::*;

wasm_bindgen_test_configure!(run_in_browser);

static STAGE1: &[u8] = include_bytes!("../../assets/student/stage1.safetensors");
static TOKENIZER: &[u8] = include_bytes!("../../assets/tokenizer.json");
static PREV: &[u8] = include_bytes!("../../assets/examples/push-t0.png");
static LAST: &[u8] = include_bytes!("../../assets/examples/push-t1.png");
static STAGE2: &[u8] = include_bytes!("../../assets/student/stage2.safetensors");
static NATIVE: &str = include_str!("fixtures/web_native_push.json");
static NATIVE_T2: &[u8] = include_bytes!("fixtures/web_native_push_t2.png");
static NATIVE_T3: &[u8] = include_bytes!("fixtures/web_native_push_t3.png");
static NATIVE_ROLLOUT: &str = include_str!("fixtures/web_native_push_rollout.json");
static NATIVE_ROLLOUT_STRIP: &[u8] = include_bytes!("fixtures/web_native_push_rollout.png");

fn now() -> f64 {
    js_sys::Date::now()
}

fn request(id: u32) -> Request {
    request_states(id, None)
}

fn request_states(id: u32, states: Option<usize>) -> Request {
    Request::Predict {
        id,
        frames: [
            FrameInput::Encoded { name: "push-t0.png".into(), bytes: PREV.to_vec().into() },
            FrameInput::Encoded { name: "push-t1.png".into(), bytes: LAST.to_vec().into() },
        ],
        prompt: "push the puck to the goal".into(),
        boxes: Some([vec![[0.4989, 0.4456, 0.5957, 0.5816]], vec![[0.5151, 0.457, 0.6116, 0.5885]]]),
        steps: None,
        seed: Some(5),
        guidance: None,
        states,
        actions: None,
    }
}

/// The wasm tiles (this build's: simd128, or relaxed-simd where built with
/// it) against plain loops, on the sizes the native test runs.
#[wasm_bindgen_test]
fn the_wasm_kernels_match_plain_loops() {
    kernel_cases::packed_product_matches_plain_loops();
    kernel_cases::convolutions_match_plain_loops();
}

#[wasm_bindgen_test]
fn shipped_model_in_the_browser_matches_native() {
    let mut s = Session::new(now as fn() -> f64);
    let t = now();
    let r = s.load(STAGE1, TOKENIZER, Some(STAGE2));
    assert!(matches!(r, Response::Load { .. }), "{r:?}");
    let load_ms = now() - t;
    let want: serde_json::Value = serde_json::from_str(NATIVE).unwrap();
    let mut last = None;
    for id in 0..3 {
        let mut out = s.handle(request(id));
        out.extend(s.run_to_end());
        last = out.pop();
    }
    let Some(Response::Prediction { states, timings_ms, frames, size, steps, .. }) = last else { panic!("{last:?}") };
    let frames = frames.expect("Stage II draws the frames");
    for (k, native) in [NATIVE_T2, NATIVE_T3].iter().enumerate() {
        let want = image::load_from_memory(native).unwrap().to_rgb8().into_raw();
        let got: Vec<u8> = frames[k].chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
        if got != want {
            let p = egopm::eval::metrics::psnr(&got, &want, size as usize, None).unwrap();
            assert!(p >= 40.0, "t={}: {p:.1} dB against the native frame", k + 2);
        }
    }
    for (k, st) in states.iter().enumerate() {
        assert_eq!(st.narration, want["narration"][k].as_str().unwrap(), "t={}", k + 2);
        for (j, b) in st.boxes.iter().enumerate() {
            for c in 0..4 {
                let w = want["boxes"][k][j][c].as_f64().unwrap() as f32;
                assert!((b[c] - w).abs() < 1e-3, "t={} box {j}: {b:?} vs native {:?}", k + 2, want["boxes"][k][j]);
            }
        }
    }
    web_sys::console::log_1(&format!("wasm timings (ms, 3rd run, {steps:?} steps a frame): load {load_ms:.0}, {timings_ms:?}").into());
}

/// The 128x128 generative path in the browser: rectified flow's Euler
/// steps guided on the action and the text, a three-downsampling VAE, Stage
/// I reading the frames' 2x2 means, on tiny random models against
/// `train/pipeline.py` (the same check and tolerance as `tests/pipeline.rs`
/// natively: boxes, narration ids, frames and every preview).
#[wasm_bindgen_test]
fn the_flow_pipeline_at_128_in_the_browser_matches_pytorch() {
    let io = candle_core::safetensors::load_buffer(include_bytes!("fixtures/pipeline_tiny_flow_io.safetensors"),
                                                   &candle_core::Device::Cpu).unwrap();
    pipeline_check::check_against_pytorch(include_bytes!("fixtures/stage1_tiny_cosmo.safetensors"),
                                          include_bytes!("fixtures/stage2_tiny_flow.safetensors"), &io);
}

/// "Dream on" in the browser: a 12-state rollout and its exported strip
/// against the native ones (`tests/fixtures/web_native_push_rollout.*`,
/// kept current by `tests/session.rs`): the same narrations, and the strip
/// (every state's frame with its boxes, what `egopm predict --rollout 12`
/// writes) exact or at least 35 dB PSNR (twelve states compound the
/// platforms' rounding).
#[wasm_bindgen_test]
fn a_rollout_in_the_browser_matches_native() {
    let mut s = Session::new(now as fn() -> f64);
    s.load(STAGE1, TOKENIZER, Some(STAGE2));
    let mut out = s.handle(request_states(1, Some(12)));
    out.extend(s.run_to_end());
    let Some(Response::Prediction { states, .. }) = out.last() else { panic!("{:?}", out.last()) };
    let want: serde_json::Value = serde_json::from_str(NATIVE_ROLLOUT).unwrap();
    let narr: Vec<&str> = states.iter().map(|s| s.narration.as_str()).collect();
    let wn: Vec<&str> = want["narration"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(narr, wn);
    let exported = s.handle(Request::Export { id: 2, of: 1 });
    let [Response::Export { strip_png, .. }] = exported.as_slice() else { panic!("no export: {exported:?}") };
    let got = image::load_from_memory(strip_png).unwrap().to_rgb8();
    let native = image::load_from_memory(NATIVE_ROLLOUT_STRIP).unwrap().to_rgb8();
    assert_eq!(got.dimensions(), native.dimensions());
    let se: f64 = got.as_raw().iter().zip(native.as_raw()).map(|(&a, &b)| (a as f64 - b as f64).powi(2)).sum();
    let mse = se / got.as_raw().len() as f64;
    let psnr = if mse == 0.0 { f64::INFINITY } else { 10.0 * (255.0f64 * 255.0 / mse).log10() };
    web_sys::console::log_1(&format!("12-state rollout strip: {psnr:.1} dB against native").into());
    assert!(psnr >= 35.0, "{psnr:.1} dB");
}
