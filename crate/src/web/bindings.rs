//! wasm-bindgen glue for the worker (`web/worker.js`): JS values in and out
//! of [`super::protocol`]'s types, the clock, and nothing else.

use wasm_bindgen::prelude::*;
use wasm_bindgen::JsCast;

use super::protocol::{ErrorKind, Request, Response};

fn now_ms() -> f64 {
    js_sys::Reflect::get(&js_sys::global(), &JsValue::from_str("performance"))
        .ok()
        .and_then(|p| p.dyn_into::<web_sys::Performance>().ok())
        .map(|p| p.now())
        .unwrap_or_else(js_sys::Date::now)
}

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

    /// Handles a `predict` or `cancel` message -> the responses.
    pub fn handle(&mut self, message: JsValue) -> Result<js_sys::Array, JsError> {
        let r = match serde_wasm_bindgen::from_value::<Request>(message) {
            Ok(req) => self.inner.handle(req),
            Err(e) => vec![Response::Error { id: None, kind: ErrorKind::Protocol, message: format!("not a message of the egopm protocol: {e}") }],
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

fn boxes_from(v: JsValue, what: &str) -> Result<Vec<crate::geometry::BBox>, JsError> {
    if v.is_null() || v.is_undefined() {
        return Ok(Vec::new());
    }
    serde_wasm_bindgen::from_value(v).map_err(|e| JsError::new(&format!("{what}: give boxes as [[x0, y0, x1, y1], …]: {e}")))
}

fn err(e: crate::Error) -> JsError {
    JsError::new(&e.to_string())
}

/// What the page's viewer shows (`egopm::render::scene::Overlay`), filled in as the
/// worker's messages arrive; drawn by [`GpuViewer`] or, on a 2D canvas,
/// from [`ViewerScene::rasterize`]. The CLI's overlay.png is the same
/// layout drawn on the CPU.
#[wasm_bindgen]
pub struct ViewerScene {
    inner: crate::render::scene::Overlay,
}

#[wasm_bindgen]
impl ViewerScene {
    #[wasm_bindgen(constructor)]
    pub fn new(size: u32, has_frames: bool) -> Result<ViewerScene, JsError> {
        Ok(ViewerScene { inner: crate::render::scene::Overlay::new(size, has_frames).map_err(err)? })
    }

    /// A new model's resolution; clears everything shown.
    pub fn reset(&mut self, size: u32, has_frames: bool) -> Result<(), JsError> {
        self.inner = crate::render::scene::Overlay::new(size, has_frames).map_err(err)?;
        Ok(())
    }

    /// The side of one panel in pixels (the input frame is best given at
    /// this size: images show at integer scales).
    pub fn panel(&self) -> u32 {
        self.inner.panel()
    }

    pub fn width(&self) -> u32 {
        self.inner.dimensions().0
    }

    pub fn height(&self) -> u32 {
        self.inner.dimensions().1
    }

    /// The last input frame as RGBA, any size.
    pub fn set_input(&mut self, width: u32, height: u32, rgba: Vec<u8>) -> Result<(), JsError> {
        self.inner.input = Some(crate::render::scene::Image::new(width, height, rgba).map_err(err)?);
        Ok(())
    }

    /// The input boxes of t = 0 and t = 1 (`null` for none).
    pub fn set_inputs(&mut self, previous: JsValue, last: JsValue) -> Result<(), JsError> {
        self.inner.inputs = [boxes_from(previous, "the previous frame's boxes")?, boxes_from(last, "the last frame's boxes")?];
        Ok(())
    }

    /// The predicted boxes of t = frame + 2.
    pub fn set_predicted(&mut self, frame: usize, boxes: JsValue) -> Result<(), JsError> {
        if frame > 1 {
            return Err(JsError::new("frame is 0 (t = 2) or 1 (t = 3)"));
        }
        let b = boxes_from(boxes, "the predicted boxes")?;
        if self.inner.predicted.len() <= frame {
            self.inner.predicted.resize(frame + 1, Vec::new());
        }
        self.inner.predicted[frame] = b;
        Ok(())
    }

    /// The frame (or latest preview) of t = frame + 2, `size`² RGBA, and its
    /// panel's label.
    pub fn set_frame(&mut self, frame: usize, size: u32, rgba: Vec<u8>, label: String) -> Result<(), JsError> {
        if frame > 1 {
            return Err(JsError::new("frame is 0 (t = 2) or 1 (t = 3)"));
        }
        self.inner.frames[frame] = Some(crate::render::scene::Image::new(size, size, rgba).map_err(err)?);
        self.inner.labels[frame + 1] = label;
        Ok(())
    }

    /// The picture on the CPU: width × height RGBA.
    pub fn rasterize(&self) -> Result<Vec<u8>, JsError> {
        Ok(self.inner.scene().map_err(err)?.rasterize())
    }
}

/// The viewer's GPU renderer on a canvas: WebGPU or WebGL2 through wgpu.
#[wasm_bindgen]
pub struct GpuViewer {
    inner: crate::render::gpu::SurfaceViewer,
}

#[wasm_bindgen]
impl GpuViewer {
    /// Starts `backend` ("webgpu" or "webgl2") on `canvas`; rejects with a
    /// message if it does not start (then use a fresh canvas for the next).
    pub async fn create(canvas: web_sys::HtmlCanvasElement, backend: String) -> Result<GpuViewer, JsError> {
        console_error_panic_hook::set_once();
        Ok(GpuViewer { inner: crate::render::gpu::SurfaceViewer::new(canvas, &backend).await.map_err(err)? })
    }

    #[wasm_bindgen(getter)]
    pub fn backend(&self) -> String {
        self.inner.backend().to_string()
    }

    /// The scene drawn by this renderer's device into an offscreen texture
    /// and read back: width × height RGBA (for tests: a WebGPU canvas
    /// cannot be read back in headless Chromium).
    pub async fn read_back(&self, scene: &ViewerScene) -> Result<Vec<u8>, JsError> {
        let sc = scene.inner.scene().map_err(err)?;
        self.inner.read_back(&sc).await.map_err(err)
    }

    /// Draws the scene; the canvas must be the scene's size.
    pub fn render(&mut self, scene: &ViewerScene) -> Result<(), JsError> {
        let sc = scene.inner.scene().map_err(err)?;
        self.inner.render(&sc).map_err(err)
    }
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
