//! wasm-bindgen glue for the worker (`web/worker.js`): JS values in and out
//! of [`super::protocol`]'s types, the clock, and nothing else.

use wasm_bindgen::prelude::*;

use super::protocol::{ErrorKind, Request, Response};

use crate::pipeline::now_ms;

fn to_js(responses: Vec<Response>) -> Result<js_sys::Array, JsError> {
    // byte buffers become Uint8Arrays, maps plain objects
    let ser = serde_wasm_bindgen::Serializer::new().serialize_maps_as_objects(true);
    let out = js_sys::Array::new();
    for r in responses {
        out.push(&serde::Serialize::serialize(&r, &ser).map_err(|e| JsError::new(&e.to_string()))?);
    }
    Ok(out)
}

/// The model session a worker holds (see `egopm::web::session::Session`).
#[wasm_bindgen]
pub struct Session {
    inner: super::session::Session<fn() -> f64>,
}

#[wasm_bindgen]
impl Session {
    #[wasm_bindgen(constructor)]
    pub fn new() -> Session {
        console_error_panic_hook::set_once();
        Session { inner: super::session::Session::new(now_ms as fn() -> f64) }
    }

    /// Loads the models from bytes -> `[load]` or `[error]`.
    pub fn load(&mut self, stage1: &[u8], tokenizer: &[u8], stage2: Option<Vec<u8>>) -> Result<js_sys::Array, JsError> {
        to_js(vec![self.inner.load(stage1, tokenizer, stage2.as_deref())])
    }

    /// `load` of files the worker has checked against the manifest's
    /// SHA-256s (given here): they are not hashed again in wasm.
    #[wasm_bindgen(js_name = loadVerified)]
    pub fn load_verified(&mut self, stage1: &[u8], stage1_sha256: &str, tokenizer: &[u8], stage2: Option<Vec<u8>>,
                         stage2_sha256: Option<String>) -> Result<js_sys::Array, JsError> {
        let s2 = match (&stage2, &stage2_sha256) {
            (Some(b), Some(h)) => Some((b.as_slice(), h.as_str())),
            (None, None) => None,
            _ => return Err(JsError::new("loadVerified: give stage2 with its SHA-256, or neither")),
        };
        to_js(vec![self.inner.load_verified((stage1, stage1_sha256), tokenizer, s2)])
    }

    /// Adds the model's out-of-domain statistics (the manifest's `ood`
    /// file) -> no responses, or the `load` error.
    #[wasm_bindgen(js_name = loadOod)]
    pub fn load_ood(&mut self, bytes: &[u8]) -> Result<js_sys::Array, JsError> {
        to_js(self.inner.load_ood(bytes).into_iter().collect())
    }

    /// Handles a `predict`, `reimagine`, `export` or `cancel` message -> the responses.
    pub fn handle(&mut self, message: JsValue) -> Result<js_sys::Array, JsError> {
        // a message that does not parse is still answered with whatever id it carries, so its caller settles
        let id = js_sys::Reflect::get(&message, &JsValue::from_str("id"))
            .ok()
            .and_then(|v| v.as_f64())
            .filter(|v| v.fract() == 0.0 && (0.0..=u32::MAX as f64).contains(v))
            .map(|v| v as u32);
        let r = match serde_wasm_bindgen::from_value::<Request>(message) {
            Ok(req) => self.inner.handle(req),
            Err(e) => vec![Response::Error { id, kind: ErrorKind::Protocol, message: format!("not a message of the egopm protocol: {e}") }],
        };
        to_js(r)
    }

    /// One unit of work of the running prediction -> the responses.
    pub fn next(&mut self) -> Result<js_sys::Array, JsError> {
        to_js(self.inner.next())
    }

    pub fn busy(&self) -> bool {
        self.inner.busy()
    }
}

impl Default for Session {
    fn default() -> Self {
        Self::new()
    }
}

/// Hex SHA-256 of bytes, to check downloads against the model manifest.
#[wasm_bindgen(js_name = sha256Hex)]
pub fn sha256_hex(bytes: &[u8]) -> String {
    super::session::sha256_hex(bytes)
}

/// Times Stage II's UNet and decoder and Stage I's narration step alone on fixed inputs (see
/// `egopm::bench::modules`; the peer benchmark's bench/peers.mjs) -> the
/// report as a JSON string.
#[wasm_bindgen(js_name = benchModules)]
pub fn bench_modules(stage2: &[u8], stage1: &[u8], inputs: &[u8], warmup: usize, runs: usize) -> Result<String, JsError> {
    console_error_panic_hook::set_once();
    let r = crate::bench::modules(now_ms, stage2, Some(stage1), inputs, warmup, runs).map_err(|e| JsError::new(&e.to_string()))?;
    serde_json::to_string(&r).map_err(|e| JsError::new(&e.to_string()))
}

/// Times a model on an example (see `egopm::bench`): the files' bytes, the
/// example's two frames, prompt and boxes (JSON `[[[x0,y0,x1,y1],…],[…]]`)
/// -> the report as a JSON string. Runs on the calling thread.
#[wasm_bindgen]
#[allow(clippy::too_many_arguments)]
pub fn bench(stage1: &[u8], tokenizer: &[u8], stage2: &[u8], prev: &[u8], last: &[u8], prompt: &str, boxes: &str,
             steps: Option<usize>, warmup: usize, runs: usize) -> Result<String, JsError> {
    console_error_panic_hook::set_once();
    let boxes: [Vec<[f32; 4]>; 2] = serde_json::from_str(boxes).map_err(|e| JsError::new(&format!("boxes: {e}")))?;
    let ex = crate::bench::Example { prev, last, prompt, boxes };
    let r = crate::bench::run(now_ms, stage1, tokenizer, stage2, &ex, steps, warmup, runs)
        .map_err(|e| JsError::new(&e.to_string()))?;
    serde_json::to_string(&r).map_err(|e| JsError::new(&e.to_string()))
}
