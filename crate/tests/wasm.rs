//! In the browser (`wasm-pack test --headless --chrome crate --test wasm`):
//! the shipped model loads from bytes and predicts, through the same session
//! the worker runs, what the native build predicts on the same input
//! (`tests/fixtures/web_native_push.json`, kept current by
//! `tests/session.rs`): boxes within 1e-3, the same narration. Prints the
//! per-stage wasm timings.
#![cfg(target_arch = "wasm32")]

use egopm::web::protocol::{FrameInput, Request, Response};
use egopm::web::session::Session;
use wasm_bindgen_test::*;

wasm_bindgen_test_configure!(run_in_browser);

static STAGE1: &[u8] = include_bytes!("../../assets/stage1.safetensors");
static TOKENIZER: &[u8] = include_bytes!("../../assets/tokenizer.json");
static PREV: &[u8] = include_bytes!("../../assets/examples/push-t0.png");
static LAST: &[u8] = include_bytes!("../../assets/examples/push-t1.png");
static NATIVE: &str = include_str!("fixtures/web_native_push.json");

fn now() -> f64 {
    js_sys::Date::now()
}

fn request(id: u32) -> Request {
    Request::Predict {
        id,
        frames: [
            FrameInput::Encoded { name: "push-t0.png".into(), bytes: PREV.to_vec().into() },
            FrameInput::Encoded { name: "push-t1.png".into(), bytes: LAST.to_vec().into() },
        ],
        prompt: "push the puck to the goal".into(),
        boxes: Some([vec![[0.30, 0.40, 0.42, 0.56]], vec![[0.32, 0.40, 0.44, 0.56]]]),
        steps: None,
        seed: Some(5),
    }
}

#[wasm_bindgen_test]
fn shipped_model_in_the_browser_matches_native() {
    let mut s = Session::new(now as fn() -> f64);
    let t = now();
    let r = s.load(STAGE1, TOKENIZER, None);
    assert!(matches!(r, Response::Load { .. }), "{r:?}");
    let load_ms = now() - t;
    let want: serde_json::Value = serde_json::from_str(NATIVE).unwrap();
    let mut last = None;
    for id in 0..4 {
        let mut out = s.handle(request(id));
        out.extend(s.run_to_end());
        last = out.pop();
    }
    let Some(Response::Prediction { states, timings_ms, .. }) = last else { panic!("{last:?}") };
    for (k, st) in states.iter().enumerate() {
        assert_eq!(st.narration, want["narration"][k].as_str().unwrap(), "t={}", k + 2);
        for (j, b) in st.boxes.iter().enumerate() {
            for c in 0..4 {
                let w = want["boxes"][k][j][c].as_f64().unwrap() as f32;
                assert!((b[c] - w).abs() < 1e-3, "t={} box {j}: {b:?} vs native {:?}", k + 2, want["boxes"][k][j]);
            }
        }
    }
    web_sys::console::log_1(&format!("wasm timings (ms, 4th run): load {load_ms:.0}, {timings_ms:?}").into());
}
