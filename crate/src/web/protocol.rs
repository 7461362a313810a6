//! Messages between the page (the `<ego-pm>` widget) and the model's Web
//! Worker. Every message is an object with a `type` field; byte fields
//! travel as `Uint8Array`s. `web/protocol.js` mirrors these types as JSDoc
//! typedefs (a test checks that both name the same variants and fields).
//!
//! Page → worker: [`Request`]. Worker → page: [`Response`]. A prediction
//! goes `predict` → `progress` (steps) / `action` / `step` … → `prediction`,
//! or ends in `error` or `cancelled`.

use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;

use crate::model::ood::OodCheck;
use crate::model::stage1::StatePrediction;

/// Page → worker.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    /// Fetch (with byte progress), cache and check the files a model
    /// manifest lists, then load them. The worker's fetcher handles this
    /// one; the session gets the bytes through [`crate::web::session::Session::load`].
    Load { manifest: String },
    /// Predict t = 2 and t = 3 (and with `states`, a rollout past them).
    /// `boxes`: the two input frames' hand boxes, normalized xyxy, up to two
    /// per frame; `steps`: denoising steps (the model's default if absent);
    /// `seed`: the starting noise; `guidance`: the guidance scales.
    Predict {
        id: u32,
        frames: [FrameInput; 2],
        prompt: String,
        #[serde(default)]
        boxes: Option<[Vec<[f32; 4]>; 2]>,
        #[serde(default)]
        steps: Option<usize>,
        #[serde(default)]
        seed: Option<u32>,
        /// Classifier-free guidance scales [action, text] (the model's own if absent).
        #[serde(default)]
        guidance: Option<[f64; 2]>,
        /// States to predict, 2 (t = 2, t = 3) to 16: past t = 3 each from
        /// the two before it ("dream on"). Default 2.
        #[serde(default)]
        states: Option<usize>,
        /// Boxes to act with in place of Stage I's, per predicted state
        /// (`null`: Stage I's own).
        #[serde(default)]
        actions: Option<Vec<Option<Vec<[f32; 4]>>>>,
    },
    /// Draw the last prediction (`of`, its id) again under other actions
    /// (per predicted state, `null`: Stage I's own): the input it encoded is
    /// reused, only what depends on the action is computed (a counterfactual
    /// while a box is dragged). Answered like `predict`, but for the `step`
    /// previews: the redraw is shown whole, so only the frames are decoded.
    Reimagine { id: u32, of: u32, actions: Vec<Option<Vec<[f32; 4]>>> },
    /// The files of the last finished prediction (`of`, its id): an animated
    /// GIF of every state and the same pictures as a PNG strip (what
    /// `egopm predict --rollout` writes). Answered by `export`.
    Export { id: u32, of: u32 },
    /// Stop the prediction `id` between two steps.
    Cancel { id: u32 },
}

/// One input frame: an image file's bytes (PNG or JPEG, checked and decoded
/// in Rust, over 20 megapixels refused from the header) or raw RGBA pixels.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum FrameInput {
    Encoded { name: String, bytes: ByteBuf },
    Rgba { name: String, width: u32, height: u32, data: ByteBuf },
}

/// Worker → page.
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Response {
    /// Download bytes (`phase: "download"`, per file) or denoising steps done
    /// (`phase: "steps"`, over both frames).
    Progress { phase: ProgressPhase, loaded: u64, total: u64, file: Option<String> },
    /// The models are loaded.
    Load { stage1: ModelInfo, stage2: Option<ModelInfo>, resolution: u32, default_steps: usize, ms: f64 },
    /// Stage I's action and narration for `frame` (0: t = 2, 1: t = 3).
    Action { id: u32, frame: usize, boxes: Vec<[f32; 4]>, narration: String, ms: f64 },
    /// One denoising step of `frame`: `index` of `total`, its time, and the
    /// predicted clean frame decoded (`size` x `size` RGBA).
    Step { id: u32, frame: usize, index: usize, total: usize, timestep: f64, ms: f64, size: u32, rgba: ByteBuf },
    /// The whole prediction: Stage I's states, Stage II's frames (RGBA, one
    /// per state; absent without a Stage II model), what was changed in the
    /// input, timings and the module's memory.
    Prediction {
        id: u32,
        states: Vec<StatePrediction>,
        frames: Option<Vec<ByteBuf>>,
        size: u32,
        steps: Option<usize>,
        seed: u32,
        prompt_truncated: bool,
        notes: Vec<String>,
        timings_ms: Timings,
        /// The WebAssembly module's linear memory after the prediction, in
        /// bytes (absent natively): what a long session's memory use is checked by.
        memory_bytes: Option<u64>,
        /// How unlike the training domains the input frames look (absent
        /// without the model's out-of-domain statistics); `flagged`: the
        /// prediction is likely meaningless.
        ood: Option<OodCheck>,
    },
    /// A finished prediction's files ([`Request::Export`]).
    Export { id: u32, of: u32, gif: ByteBuf, strip_png: ByteBuf },
    Error { id: Option<u32>, kind: ErrorKind, message: String },
    Cancelled { id: u32 },
}

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum ProgressPhase {
    Download,
    Steps,
}

/// What kind of failure an `error` is, so the page can word it.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// The user's input (frames, prompt, boxes) was refused.
    Input,
    /// Weights or tokenizer could not be fetched, checked or loaded.
    Load,
    /// `predict` before the models loaded.
    NotLoaded,
    /// `predict` while another prediction runs.
    Busy,
    /// A message that does not follow this protocol.
    Protocol,
    /// The model failed while running.
    Model,
}

/// A loaded model file.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ModelInfo {
    pub bytes: usize,
    pub sha256: String,
}

/// Per-stage times of one prediction, in milliseconds.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Timings {
    /// Input decoding and Φ_V of the input frames.
    pub input: f64,
    /// Stage I for both frames, with Stage II's conditions and Φ_V of the
    /// drawn t = 2.
    pub stage1: f64,
    /// Every denoising step (UNet) of both frames.
    pub denoise: f64,
    /// Decoding latents to images: every step's preview and the frames.
    pub decode: f64,
    pub total: f64,
}
