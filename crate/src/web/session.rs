//! What the model's Web Worker runs: loaded models and at most one running
//! prediction, driven one unit of work at a time ([`Session::next`]) so the
//! worker can post every step and take a `cancel` between any two. Plain
//! Rust: the native tests drive it exactly as the worker does.

use super::protocol::{ErrorKind, FrameInput, ModelInfo, ProgressPhase, Request, Response, Timings};
use crate::error::{Error, Result};
use crate::io::frames::{self, Frame};
use crate::model::stage1::StatePrediction;
use crate::pipeline::{Event, Pipeline, Run};
use std::sync::Arc;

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
        let s1 = ModelInfo { bytes: stage1.len(), sha256: pipeline.stage1_sha256().map_or_else(|| sha256_hex(stage1), str::to_string) };
        Ok(Models { pipeline, info: (s1, stage2.map(info)) })
    }

    /// From files the caller has checked against these SHA-256s (the
    /// manifest's; [`Pipeline::from_verified`]): the weight files are not
    /// hashed again (only the small tokenizer, against the weights' header).
    pub fn from_verified(stage1: (&[u8], &str), tokenizer: &[u8], stage2: Option<(&[u8], &str)>) -> Result<Self> {
        let pipeline = Pipeline::from_verified(stage1.0, tokenizer, stage2.map(|s| s.0), stage1.1)?;
        let info = |(b, sha): (&[u8], &str)| ModelInfo { bytes: b.len(), sha256: sha.to_string() };
        Ok(Models { pipeline, info: (info(stage1), stage2.map(info)) })
    }

    pub fn resolution(&self) -> u32 {
        self.pipeline.resolution()
    }
}

/// A prediction's settings past its input.
#[derive(Clone, PartialEq)]
struct Options {
    steps: Option<usize>,
    guidance: Option<[f64; 2]>,
    states: usize,
    actions: Vec<Option<Vec<[f32; 4]>>>,
}

struct Active {
    id: u32,
    reimagined: bool,
    run: Run,
    ood: Option<crate::model::ood::OodCheck>,
    input: Arc<Vec<u8>>,
    seed: u32,
    notes: Vec<String>,
    timings: Timings,
    start: f64,
    done_steps: u64,
    total_steps: u64,
}

/// The last prediction's run as it started (its input encoded, no step
/// taken): what `reimagine` draws again under other actions.
struct Last {
    id: u32,
    base: Run,
    /// Stage I's own t = 2, once the prediction has made it (Stage I of t = 2
    /// reads only the input, so a redraw under other actions reuses it).
    first: Option<crate::model::stage1::StepOutput>,
    seed: u32,
    notes: Vec<String>,
    /// What the run was started from, but for the seed: a prediction of
    /// the same starts from `base` with other noise, not encoded again.
    key: InputKey,
}

/// A prediction's input as the model reads it (the decoded frames at its
/// resolution, RGB, the last one a rollout's first picture; the prompt,
/// the boxes) and its settings, the seed aside.
#[derive(Clone, PartialEq)]
struct InputKey {
    frames: [Arc<Vec<u8>>; 2],
    prompt: String,
    boxes: Option<[Vec<[f32; 4]>; 2]>,
    opts: Options,
}

/// A finished prediction's pictures, for `export`: the last prediction's
/// and the last re-imagined one's.
struct Finished {
    id: u32,
    reimagined: bool,
    input: Arc<Vec<u8>>,
    states: Vec<StatePrediction>,
    frames: Vec<Vec<u8>>,
    size: u32,
}

/// The worker's state. `clock` returns milliseconds (`performance.now()`
/// in the browser, a monotonic clock natively).
pub struct Session<C: Fn() -> f64> {
    models: Option<Models>,
    active: Option<Active>,
    last: Option<Last>,
    finished: Vec<Finished>,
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
        Session { models: None, active: None, last: None, finished: Vec::new(), clock }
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
        self.take(t, Models::from_bytes(stage1, tokenizer, stage2))
    }

    /// [`Session::load`] of files the caller has checked against these
    /// SHA-256s (the worker checks every file against the model manifest):
    /// they are not hashed again ([`Models::from_verified`]).
    pub fn load_verified(&mut self, stage1: (&[u8], &str), tokenizer: &[u8], stage2: Option<(&[u8], &str)>) -> Response {
        let t = (self.clock)();
        self.take(t, Models::from_verified(stage1, tokenizer, stage2))
    }

    /// The models loaded since `t`, or the load's error.
    fn take(&mut self, t: f64, models: Result<Models>) -> Response {
        (self.active, self.last) = (None, None);
        self.finished.clear();
        match models {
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

    /// Adds the model's out-of-domain statistics (the manifest's `ood` file):
    /// every prediction then says how unlike the training domains its input
    /// frames look. `None` when they load, else the `load` error.
    pub fn load_ood(&mut self, bytes: &[u8]) -> Option<Response> {
        let Some(m) = &mut self.models else { return Some(error(None, ErrorKind::NotLoaded, "load the model before its out-of-domain statistics")) };
        match crate::model::ood::OodStats::from_bytes(bytes, "ood").and_then(|s| m.pipeline.set_ood(s)) {
            Ok(()) => None,
            Err(e) => Some(error(None, ErrorKind::Load, e)),
        }
    }

    /// Handles a `predict`, `reimagine` or `cancel` (a `load` names a
    /// manifest, which the worker's fetcher turns into [`Session::load`]).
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
            Request::Predict { id, frames, prompt, boxes, steps, seed, guidance, states, actions } => {
                if let Some(r) = self.refuse(id) {
                    return vec![r];
                }
                let seed = seed.unwrap_or(0);
                let start = (self.clock)();
                let opts = Options { steps, guidance, states: states.unwrap_or(2), actions: actions.unwrap_or_default() };
                let begun = self.start(&frames, &prompt, boxes, opts, seed, start).and_then(|(run, input, notes, timings, key)| {
                    // the same input again (another seed): Stage I's t = 2 kept (`run` shares the encoding)
                    let first = self.last.take().filter(|l| l.key == key).and_then(|l| l.first);
                    self.last = Some(Last { id, base: run.clone(), first, seed, notes: notes.clone(), key });
                    self.begin(id, false, run, input, seed, notes, timings, start)
                });
                self.settle(id, begun)
            }
            Request::Reimagine { id, of, actions } => {
                if let Some(r) = self.refuse(id) {
                    return vec![r];
                }
                let start = (self.clock)();
                let begun = match &self.last {
                    Some(l) if l.id == of => l.base.with_actions(&actions, l.first.clone()).and_then(|mut run| {
                        // the page shows a redraw whole (a drag asks for many in a row): no step previews
                        run.set_previews(false);
                        self.begin(id, true, run, l.key.frames[1].clone(), l.seed, l.notes.clone(), Timings::default(), start)
                    }),
                    Some(l) => Err(Error::Invalid(format!("prediction {of} is not the last one ({}); predict again or reimagine that one", l.id))),
                    None => Err(Error::Invalid(format!("no prediction {of} to reimagine: predict first"))),
                };
                self.settle(id, begun)
            }
            Request::Export { id, of } => match self.finished.iter().find(|f| f.id == of) {
                Some(f) => {
                    let drawn: Vec<&[u8]> = f.frames.iter().map(|v| v.as_slice()).collect();
                    match crate::render::draw::rollout_files(&f.input, &drawn, &f.states, f.size) {
                        Ok(files) => vec![Response::Export { id, of, gif: files.gif.into(), strip_png: files.strip_png.into() }],
                        Err(e) => vec![error(Some(id), ErrorKind::Model, e)],
                    }
                }
                None => {
                    let have: Vec<String> = self.finished.iter().map(|f| f.id.to_string()).collect();
                    let which = if have.is_empty() { "none".to_string() } else { have.join(", ") };
                    vec![error(Some(id), ErrorKind::Input,
                               format!("prediction {of} is neither the last one nor the last re-imagined one with frames ({which}); export one of those"))]
                }
            },
        }
    }

    /// The answer to a prediction that cannot start now (one running, or no model).
    fn refuse(&self, id: u32) -> Option<Response> {
        if let Some(a) = &self.active {
            return Some(error(Some(id), ErrorKind::Busy, format!("prediction {} is still running; cancel it or wait for it", a.id)));
        }
        self.models.is_none().then(|| error(Some(id), ErrorKind::NotLoaded, "the model is not loaded yet"))
    }

    fn settle(&mut self, id: u32, begun: Result<(Option<Active>, Response)>) -> Vec<Response> {
        match begun {
            Ok((a, r)) => {
                self.active = a;
                vec![r]
            }
            Err(e) => vec![error(Some(id), ErrorKind::Input, e)],
        }
    }

    /// The input decoded and encoded (or, for the last prediction's input
    /// and settings, its encoding reused with this seed's noise): the run
    /// before its first step, the notes on the input, the input's time and
    /// what identifies the input.
    fn start(&self, inputs: &[FrameInput; 2], prompt: &str, boxes: Option<[Vec<[f32; 4]>; 2]>, opts: Options, seed: u32,
             start: f64) -> Result<(Run, Arc<Vec<u8>>, Vec<String>, Timings, InputKey)> {
        let m = self.models.as_ref().ok_or_else(|| Error::Invalid("the model is not loaded yet".into()))?;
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
        if let Some(n) = opts.steps.filter(|n| !(1..=1000).contains(n)) {
            return Err(Error::Invalid(format!("steps must be between 1 and 1000, got {n}")));
        }
        let [f0, f1] = fr;
        let key = InputKey { frames: [Arc::new(f0.rgb), Arc::new(f1.rgb)], prompt: prompt.to_string(), boxes, opts };
        if let Some(l) = self.last.as_ref().filter(|l| l.key == key) {
            let run = l.base.reseeded(seed as u64, l.first.clone())?;
            timings.input = (self.clock)() - start;
            return Ok((run, key.frames[1].clone(), notes, timings, key));
        }
        let mut req = crate::pipeline::Request::new([key.frames[0].as_slice(), key.frames[1].as_slice()], key.boxes.clone(), prompt, seed as u64);
        (req.steps, req.guidance, req.states) = (key.opts.steps, key.opts.guidance, key.opts.states);
        req.actions = key.opts.actions.clone();
        let run = p.start(&req)?;
        timings.input += run.times().input;
        Ok((run, key.frames[1].clone(), notes, timings, key))
    }

    /// A run that has not started, begun: with Stage II the first progress
    /// and the active prediction; without, the whole prediction at once.
    #[allow(clippy::too_many_arguments)]
    fn begin(&self, id: u32, reimagined: bool, mut run: Run, input: Arc<Vec<u8>>, seed: u32, notes: Vec<String>, mut timings: Timings, start: f64)
             -> Result<(Option<Active>, Response)> {
        let m = self.models.as_ref().ok_or_else(|| Error::Invalid("the model is not loaded yet".into()))?;
        let (p, size) = (&m.pipeline, m.resolution());
        let ood = p.check_ood(&run).transpose()?;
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
                ood,
            };
            return Ok((None, r));
        }
        let total_steps = (run.n_states() * run.steps_per_frame()) as u64;
        let r = Response::Progress { phase: ProgressPhase::Steps, loaded: 0, total: total_steps, file: None };
        Ok((Some(Active { id, reimagined, run, ood, input, seed, notes, timings, start, done_steps: 0, total_steps }), r))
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
                if let (0, Some(l)) = (frame, self.last.as_mut().filter(|l| l.id == id && l.first.is_none())) {
                    l.first = a.run.own_first().cloned();
                }
                let state = a.run.outputs().get(frame).cloned().ok_or_else(|| Error::Invalid("no Stage I output".into()));
                match state.and_then(|o| p.state(o)) {
                    Ok(s) => vec![Response::Action { id, frame, boxes: s.boxes, narration: s.narration, ms }],
                    Err(e) => return vec![error(Some(id), ErrorKind::Model, e)],
                }
            }
            Some(Event::Step { frame, index, total, timestep, ms, preview, .. }) => {
                a.done_steps += 1;
                let progress = Response::Progress { phase: ProgressPhase::Steps, loaded: a.done_steps, total: a.total_steps, file: None };
                match preview.map(|p| crate::pipeline::tensor_to_rgb(&p)) {
                    Some(Ok(p)) => vec![Response::Step { id, frame, index, total, timestep, ms, size: m.resolution(), rgba: rgba(&p).into() },
                                        progress],
                    Some(Err(e)) => return vec![error(Some(id), ErrorKind::Model, e)],
                    // a redraw (reimagine) is shown whole: its steps report progress only
                    None if a.reimagined => vec![progress],
                    None => return vec![error(Some(id), ErrorKind::Model, "a step without its preview")],
                }
            }
            Some(Event::Frame { .. }) => vec![],
            None => {
                let Active { run, input, seed, notes, mut timings, start, reimagined, ood, .. } = a;
                let steps = Some(run.steps_per_frame());
                let t = run.times();
                (timings.stage1, timings.denoise, timings.decode) = (t.stage1, t.denoise, t.decode);
                return match p.finish(run) {
                    Ok(fp) => {
                        timings.total = (self.clock)() - start;
                        let Some([f2, f3]) = fp.frames else { return vec![error(Some(id), ErrorKind::Model, "no frames were drawn")] };
                        let frames: Vec<Vec<u8>> = [f2, f3].into_iter().chain(fp.rollout).collect();
                        let states = fp.prediction.states;
                        let out = frames.iter().map(|f| rgba(f).into()).collect();
                        // a prediction replaces both; a re-imagined one the last re-imagined one
                        self.finished.retain(|f| reimagined && !f.reimagined);
                        self.finished.push(Finished { id, reimagined, input, states: states.clone(), frames, size: fp.size as u32 });
                        vec![Response::Prediction {
                            id,
                            states,
                            frames: Some(out),
                            size: fp.size as u32,
                            steps,
                            seed,
                            prompt_truncated: fp.prediction.prompt_truncated,
                            notes,
                            timings_ms: timings,
                            memory_bytes: memory_bytes(),
                            ood,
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
