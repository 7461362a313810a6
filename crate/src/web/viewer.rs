//! wasm-bindgen glue for the viewer on the page's main thread
//! (`web/viewer.js`): the scene ([`crate::render::scene`]) and its GPU
//! renderer ([`crate::render::gpu`]). It needs no model, so the main thread
//! loads the small module built without the `model` feature (`pkg-viewer/`).

use wasm_bindgen::prelude::*;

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

    /// What lies under the picture's pixel (x, y): `{panel, x, y, state,
    /// index}` (the panel, the normalized position on it, the predicted
    /// state and box there or null), or null off the panels.
    pub fn pick(&self, x: f32, y: f32) -> Result<JsValue, JsError> {
        serde_wasm_bindgen::to_value(&self.inner.pick(x, y)).map_err(|e| JsError::new(&e.to_string()))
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

    /// Why the device was lost, or undefined while it is not.
    pub fn lost(&self) -> Option<String> {
        self.inner.lost()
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
