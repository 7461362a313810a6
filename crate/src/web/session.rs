//! What the model's Web Worker runs: loaded models and at most one running
//! prediction, driven one unit of work at a time ([`Session::next`]) so the
//! worker can post every step and take a `cancel` between any two. Plain
//! Rust: the native tests drive it exactly as the worker does.

use super::protocol::{ErrorKind, FrameInput, ModelInfo, ProgressPhase, Request, Response, Timings};
use crate::error::{Error, Result};
use crate::io::frames::{self, Frame};
use crate::pipeline::{Event, Pipeline, Run};

pub use crate::io::sha256_hex;

/// The loaded model and the sizes and hashes of its files.
pub struct Models {
    pub pipeline: Pipeline,
    info: (ModelInfo, Option<ModelInfo>),
}

impl Models {
    pub fn from_bytes(stage1: &[u8], tokenizer: &[u8], stage2: Option<&[u8]>) -> Result<Self> {
        let pipeline = Pipeline::from_bytes(stage1, tokenizer, stage2)?;
        let info = |b: &[u8]| ModelInfo { bytes: b.len(), sha256: sha256_hex(b) };
        Ok(Models { pipeline, info: (info(stage1), stage2.map(info)) })
    }

    pub fn resolution(&self) -> u32 {
        self.pipeline.resolution()
    }
}

struct Active {
    id: u32,
    run: Run,
    seed: u32,
    notes: Vec<String>,
    timings: Timings,
    start: f64,
    done_steps: u64,
    total_steps: u64,
}

/// The worker's state. `clock` returns milliseconds (`performance.now()`
/// in the browser, a monotonic clock natively).
pub struct Session<C: Fn() -> f64> {
    models: Option<Models>,
    active: Option<Active>,
    clock: C,
}

fn error(id: Option<u32>, kind: ErrorKind, e: impl std::fmt::Display) -> Response {
    Response::Error { id, kind, message: e.to_string() }
}

fn rgba(rgb: &[u8]) -> Vec<u8> {
    rgb.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect()
}

fn decode_inputs(inputs: &[FrameInput; 2], size: u32) -> Result<[Frame; 2]> {
    let one = |f: &FrameInput| match f {
        FrameInput::Encoded { name, bytes } => frames::decode_frame(bytes, name, size),
        FrameInput::Rgba { name, width, height, data } => frames::from_rgba(data.to_vec(), *width, *height, name, size),
    };
    let mut out = [one(&inputs[0])?, one(&inputs[1])?];
    frames::note_sizes(&mut out);
    Ok(out)
}

impl<C: Fn() -> f64> Session<C> {
    pub fn new(clock: C) -> Self {
        Session { models: None, active: None, clock }
    }

    pub fn models(&self) -> Option<&Models> {
        self.models.as_ref()
    }

    /// A prediction is running.
    pub fn busy(&self) -> bool {
        self.active.is_some()
    }

    /// Loads the models from bytes (a running prediction is cancelled).
    pub fn load(&mut self, stage1: &[u8], tokenizer: &[u8], stage2: Option<&[u8]>) -> Response {
        let t = (self.clock)();
        self.active = None;
        match Models::from_bytes(stage1, tokenizer, stage2) {
            Ok(m) => {
                let default_steps = m.pipeline.stage2.as_ref().map(|s| s.cfg.steps).unwrap_or(0);
                let r = Response::Load {
                    stage1: m.info.0.clone(),
                    stage2: m.info.1.clone(),
                    resolution: m.resolution(),
                    default_steps,
                    ms: (self.clock)() - t,
                };
                self.models = Some(m);
                r
            }
            Err(e) => error(None, ErrorKind::Load, e),
        }
    }

    /// Handles a `predict` or `cancel` (a `load` names a manifest, which the
    /// worker's fetcher turns into [`Session::load`]).
    pub fn handle(&mut self, req: Request) -> Vec<Response> {
        match req {
            Request::Load { manifest } => {
                vec![error(None, ErrorKind::Protocol, format!("load {manifest:?}: the worker fetches the files and calls Session::load"))]
            }
            Request::Cancel { id } => match &self.active {
                Some(a) if a.id == id => {
                    self.active = None;
                    vec![Response::Cancelled { id }]
                }
                _ => vec![],
            },
            Request::Predict { id, frames, prompt, boxes, steps, seed, guidance } => {
                if let Some(a) = &self.active {
                    return vec![error(Some(id), ErrorKind::Busy, format!("prediction {} is still running; cancel it or wait for it", a.id))];
                }
                let Some(m) = &self.models else {
                    return vec![error(Some(id), ErrorKind::NotLoaded, "the model is not loaded yet")];
                };
                let seed = seed.unwrap_or(0);
                let start = (self.clock)();
                match self.start(m, id, &frames, &prompt, boxes, (steps, guidance), seed, start) {
                    Ok((None, r)) => vec![r],
                    Ok((Some(a), r)) => {
                        self.active = Some(a);
                        vec![r]
                    }
                    Err(e) => vec![error(Some(id), ErrorKind::Input, e)],
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn start(&self, m: &Models, id: u32, inputs: &[FrameInput; 2], prompt: &str, boxes: Option<[Vec<[f32; 4]>; 2]>,
             (steps, guidance): (Option<usize>, Option<[f64; 2]>), seed: u32, start: f64) -> Result<(Option<Active>, Response)> {
        let size = m.resolution();
        if prompt.trim().is_empty() {
            return Err(Error::Invalid("the prompt is empty; say what the hand should do".into()));
        }
        let fr = decode_inputs(inputs, size)?;
        let notes: Vec<String> = fr
            .iter()
            .zip(inputs)
            .flat_map(|(f, i)| {
                let name = match i {
                    FrameInput::Encoded { name, .. } | FrameInput::Rgba { name, .. } => name.clone(),
                };
                f.notes.iter().map(move |n| format!("{name}: {n}"))
            })
            .collect();
        let mut timings = Timings { input: (self.clock)() - start, ..Timings::default() };
        let p = &m.pipeline;
        if let Some(n) = steps.filter(|n| !(1..=1000).contains(n)) {
            return Err(Error::Invalid(format!("steps must be between 1 and 1000, got {n}")));
        }
        let mut req = crate::pipeline::Request::new([&fr[0].rgb, &fr[1].rgb], boxes, prompt, seed as u64);
        (req.steps, req.guidance) = (steps, guidance);
        let mut run = p.start(&req)?;
        timings.input += run.times().input;
        if p.stage2.is_none() {
            // Stage I alone: both states at once (two units of work, a few milliseconds)
            run.run_to_end(&p.stage1, None)?;
            timings.stage1 = run.times().stage1;
            let fp = p.finish(run)?;
            timings.total = (self.clock)() - start;
            let r = Response::Prediction {
                id,
                states: fp.prediction.states,
                frames: None,
                size,
                steps: None,
                seed,
                prompt_truncated: fp.prediction.prompt_truncated,
                notes,
                timings_ms: timings,
                memory_bytes: memory_bytes(),
            };
            return Ok((None, r));
        }
        let total_steps = 2 * run.steps_per_frame() as u64;
        let r = Response::Progress { phase: ProgressPhase::Steps, loaded: 0, total: total_steps, file: None };
        Ok((Some(Active { id, run, seed, notes, timings, start, done_steps: 0, total_steps }), r))
    }

    /// Advances the running prediction by one unit of work and returns what
    /// it produced (nothing when idle). The last call returns `prediction`.
    pub fn next(&mut self) -> Vec<Response> {
        let Some(mut a) = self.active.take() else { return vec![] };
        let Some(m) = &self.models else { return vec![] };
        let id = a.id;
        let p = &m.pipeline;
        let ev = match p.next(&mut a.run) {
            Ok(ev) => ev,
            Err(e) => return vec![error(Some(id), ErrorKind::Model, e)],
        };
        let out = match ev {
            Some(Event::Action { frame, ms }) => {
                let state = a.run.outputs().get(frame).cloned().ok_or_else(|| Error::Invalid("no Stage I output".into()));
                match state.and_then(|o| p.state(o)) {
                    Ok(s) => vec![Response::Action { id, frame, boxes: s.boxes, narration: s.narration, ms }],
                    Err(e) => return vec![error(Some(id), ErrorKind::Model, e)],
                }
            }
            Some(Event::Step { frame, index, total, timestep, ms, preview, .. }) => {
                a.done_steps += 1;
                let preview = match preview.map(|p| crate::pipeline::tensor_to_rgb(&p)) {
                    Some(Ok(p)) => p,
                    Some(Err(e)) => return vec![error(Some(id), ErrorKind::Model, e)],
                    None => return vec![error(Some(id), ErrorKind::Model, "a step without its preview")],
                };
                vec![
                    Response::Step { id, frame, index, total, timestep, ms, size: m.resolution(), rgba: rgba(&preview).into() },
                    Response::Progress { phase: ProgressPhase::Steps, loaded: a.done_steps, total: a.total_steps, file: None },
                ]
            }
            Some(Event::Frame { .. }) => vec![],
            None => {
                let Active { run, seed, notes, mut timings, start, .. } = a;
                let steps = Some(run.steps_per_frame());
                let t = run.times();
                (timings.stage1, timings.denoise, timings.decode) = (t.stage1, t.denoise, t.decode);
                return match p.finish(run) {
                    Ok(fp) => {
                        timings.total = (self.clock)() - start;
                        let Some(frames) = fp.frames else { return vec![error(Some(id), ErrorKind::Model, "no frames were drawn")] };
                        vec![Response::Prediction {
                            id,
                            states: fp.prediction.states,
                            frames: Some([rgba(&frames[0]).into(), rgba(&frames[1]).into()]),
                            size: fp.size as u32,
                            steps,
                            seed,
                            prompt_truncated: fp.prediction.prompt_truncated,
                            notes,
                            timings_ms: timings,
                            memory_bytes: memory_bytes(),
                        }]
                    }
                    Err(e) => vec![error(Some(id), ErrorKind::Model, e)],
                };
            }
        };
        self.active = Some(a);
        out
    }

    /// Runs the active prediction to its end (native callers and tests).
    pub fn run_to_end(&mut self) -> Vec<Response> {
        let mut out = Vec::new();
        while self.busy() {
            out.extend(self.next());
        }
        out
    }
}

/// The module's linear memory in bytes (wasm; `None` natively).
fn memory_bytes() -> Option<u64> {
    #[cfg(target_arch = "wasm32")]
    {
        Some(core::arch::wasm32::memory_size(0) as u64 * 65536)
    }
    #[cfg(not(target_arch = "wasm32"))]
    {
        None
    }
}
