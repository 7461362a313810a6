//! The whole Ego-PM prediction, Algorithm 1 at inference, written once:
//! Stage I predicts the action and narration of t = 2, Stage II draws frame
//! t = 2 by denoising its latent, Stage I predicts t = 3 from (t = 1,
//! t̂ = 2) with the drawn frame, Stage II draws t = 3. Without Stage II,
//! t̂ = 2 enters the second step as a `[MASK]` frame with its predicted action
//! (Stage I's CoSMo rollout). Mirror: `train/pipeline.py` (whose doc comment
//! lists Stage II's inputs).
//!
//! [`Pipeline`] owns the models; [`Pipeline::start`] turns a [`Request`] into
//! a [`Run`], a state machine whose [`Run::next`] does one unit of work
//! (Stage I for a frame, one denoising step, one decode) and says what it
//! did as an [`Event`] with its time, so a caller can stream every step and
//! stop between any two (the browser worker yields to its message loop
//! there, which is how a cancel gets through). The CLI, the worker session,
//! the benchmark and the evaluations all drive a `Run`; no other loop over
//! Algorithm 1 or the denoising steps exists.

use std::sync::Mutex;

use candle_core::{Device, Tensor};

use crate::diffusion::{gaussian_noise, Scheduler};
use crate::error::{Error, Result};
use crate::geometry::BBox;
use crate::model::clip::frames_to_tensor;
use crate::model::stage1::{box_digits, Action, ActionMode, Prediction, Sampling, StageOne, StateInput, StatePrediction,
                           StepOutput, ACTION_DIM, N_BOXES, TEXT_DIGITS};
use crate::model::ood::{describe, OodCheck, OodStats};
use crate::model::stage2::StageTwo;
use crate::model::tokenizer::TextTokenizer;

/// Milliseconds on a monotonic clock (`performance.now()` in the browser).
pub fn now_ms() -> f64 {
    #[cfg(not(target_arch = "wasm32"))]
    {
        static START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
        START.get_or_init(std::time::Instant::now).elapsed().as_secs_f64() * 1e3
    }
    #[cfg(target_arch = "wasm32")]
    {
        use wasm_bindgen::{JsCast, JsValue};
        js_sys::Reflect::get(&js_sys::global(), &JsValue::from_str("performance"))
            .ok()
            .and_then(|p| p.dyn_into::<web_sys::Performance>().ok())
            .map(|p| p.now())
            .unwrap_or_else(js_sys::Date::now)
    }
}

/// Stage I, its tokenizer and (optionally) Stage II: one model.
pub struct Pipeline {
    pub stage1: StageOne,
    pub tokenizer: TextTokenizer,
    pub stage2: Option<StageTwo>,
    /// The out-of-domain statistics of Stage I's Φ_V ([`Pipeline::set_ood`]).
    pub ood: Option<OodStats>,
    /// SHA-256 of Stage I's file, where the pipeline was made from bytes.
    stage1_sha256: Option<String>,
    /// ψ of the last prompt drawn, by its ids: a new input with the same
    /// prompt (new frames, Try again, the futures) does not encode it again.
    psi: Mutex<Option<(Vec<u32>, Tensor)>>,
}

/// One prediction to make.
#[derive(Debug, Clone)]
pub struct Request<'a> {
    /// The two input frames, oldest first, (S, S, 3) RGB at the model's resolution.
    pub frames: [&'a [u8]; 2],
    /// Their hand boxes (normalized xyxy, up to two a frame), or none.
    pub boxes: Option<[Vec<BBox>; 2]>,
    /// Their robot states (end-effector xyz, gripper opening), or none.
    pub robot_states: Option<[[f32; 4]; 2]>,
    /// The first input state is the paper's `[MASK]` state (an episode's
    /// first frame has no history): its frame, boxes and state are not read.
    pub first_masked: bool,
    /// Draw the next frames with Stage II (where the model has it); `false`:
    /// Stage I alone (boxes, robot state, narration), as a controller needs.
    pub draw: bool,
    pub prompt: &'a str,
    /// Denoising steps (default: the Stage II file's).
    pub steps: Option<usize>,
    /// The starting noise's seed (and Stage I's, where it samples).
    pub seed: u64,
    /// How Stage I chooses narration tokens (Stage II draws from the narration chosen).
    pub sampling: Sampling,
    /// Decode every step's predicted clean frame ([`Event::Step`]'s preview).
    pub previews: bool,
    /// Classifier-free guidance scales (action, text); default: the Stage II file's.
    pub guidance: Option<[f64; 2]>,
    /// States to predict: 2 (t = 2 and t = 3, the paper's prediction) up to
    /// [`MAX_STATES`]; past t = 3 each from the two before it, as Algorithm 1
    /// draws t = 3 (a rollout: "dream on").
    pub states: usize,
    /// Boxes to act with in place of Stage I's, per predicted state (`None`:
    /// Stage I's own): a counterfactual action, which Stage II draws and the
    /// next state reads.
    pub actions: Vec<Option<Vec<BBox>>>,
}

/// The most states one run predicts (t = 2 … t = 17).
pub const MAX_STATES: usize = 16;

impl<'a> Request<'a> {
    /// Greedy narration, the file's steps and guidance, previews on, no
    /// robot state, frames drawn where the model has Stage II.
    pub fn new(frames: [&'a [u8]; 2], boxes: Option<[Vec<BBox>; 2]>, prompt: &'a str, seed: u64) -> Self {
        Request {
            frames,
            boxes,
            robot_states: None,
            first_masked: false,
            draw: true,
            prompt,
            steps: None,
            seed,
            sampling: Sampling::Greedy,
            previews: true,
            guidance: None,
            states: 2,
            actions: Vec::new(),
        }
    }
}

impl Pipeline {
    /// Checks that the parts are one model (the tokenizer, the frame
    /// sizes: Stage II draws Stage I's or a power-of-two multiple of it,
    /// which Stage I reads averaged down, as the dataset's smaller frames are).
    pub fn new(stage1: StageOne, tokenizer: TextTokenizer, stage2: Option<StageTwo>) -> Result<Self> {
        stage1.check_tokenizer(&tokenizer)?;
        if let Some(s2) = &stage2 {
            let (drawn, read) = (s2.cfg.vae.image_size, stage1.cfg.clip.image_size);
            if drawn < read || drawn % read != 0 || !(drawn / read).is_power_of_two() {
                return Err(Error::Invalid(format!(
                    "stage2 draws {drawn}x{drawn} frames but stage1 reads {read}x{read}: the two files are not one model"
                )));
            }
        }
        Ok(Pipeline { stage1, tokenizer, stage2, ood: None, stage1_sha256: None, psi: Mutex::new(None) })
    }

    /// From the files' bytes; weights that name their tokenizer refuse another.
    pub fn from_bytes(stage1: &[u8], tokenizer: &[u8], stage2: Option<&[u8]>) -> Result<Self> {
        Self::from_files(stage1, tokenizer, stage2, None)
    }

    /// From files whose SHA-256 the caller has checked against a model
    /// manifest (the browser's worker does, with the browser's own SHA-256):
    /// `stage1_sha256` is taken as given and the weight files' own checksums
    /// are not computed again.
    pub fn from_verified(stage1: &[u8], tokenizer: &[u8], stage2: Option<&[u8]>, stage1_sha256: &str) -> Result<Self> {
        Self::from_files(stage1, tokenizer, stage2, Some(stage1_sha256))
    }

    fn from_files(stage1: &[u8], tokenizer: &[u8], stage2: Option<&[u8]>, verified: Option<&str>) -> Result<Self> {
        use crate::io::weights::WeightFile;
        let parse = |b, name, kind| if verified.is_some() { WeightFile::parse_verified(b, name, kind) } else { WeightFile::parse(b, name, kind) };
        let wf1 = parse(stage1, "stage1", StageOne::KIND)?;
        wf1.check_tokenizer(tokenizer, "stage1")?;
        let s1 = StageOne::from_weights(&wf1, "stage1")?;
        let tok = TextTokenizer::from_bytes(tokenizer)?;
        let s2 = match stage2 {
            Some(b) => {
                let wf2 = parse(b, "stage2", StageTwo::KIND)?;
                wf2.check_tokenizer(tokenizer, "stage2")?;
                Some(StageTwo::from_weights(&wf2, "stage2")?)
            }
            None => None,
        };
        let mut p = Pipeline::new(s1, tok, s2)?;
        p.stage1_sha256 = Some(verified.map_or_else(|| crate::io::sha256_hex(stage1), str::to_string));
        Ok(p)
    }

    /// The SHA-256 of the Stage I file the pipeline was read from (none for one built from models).
    pub fn stage1_sha256(&self) -> Option<&str> {
        self.stage1_sha256.as_deref()
    }

    /// Checks predictions' input frames against `stats` (made by `egopm ood
    /// fit` with this Stage I: statistics of another one's features are refused).
    pub fn set_ood(&mut self, stats: OodStats) -> Result<()> {
        if let Some(sha) = &self.stage1_sha256 {
            if *sha != stats.stage1_sha256 {
                return Err(Error::Invalid(format!(
                    "the out-of-domain statistics were made with another Stage I (SHA-256 {}…, this one {}…): run `egopm ood fit` again",
                    &stats.stage1_sha256[..stats.stage1_sha256.len().min(12)], &sha[..12])));
            }
        }
        let dim = 2 * self.stage1.cfg.clip.vision_width;
        if stats.domains[0].mean.len() != dim {
            return Err(Error::Invalid(format!("out-of-domain statistics of {} numbers; this Stage I describes a frame with {dim}",
                                              stats.domains[0].mean.len())));
        }
        self.ood = Some(stats);
        Ok(())
    }

    /// The out-of-domain check of a run's input frames (`None` without statistics).
    pub fn check_ood(&self, run: &Run) -> Option<Result<OodCheck>> {
        self.ood.as_ref().filter(|_| !run.described().is_empty()).map(|s| s.check(run.described()))
    }

    /// From a model manifest (`assets/model.json`), every file checked
    /// against it.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn from_manifest(path: &std::path::Path) -> Result<Self> {
        let f = crate::io::manifest::read(path)?;
        let mut p = Pipeline::from_bytes(&f.stage1, &f.tokenizer, f.stage2.as_deref())?;
        if let Some(b) = &f.ood {
            p.set_ood(OodStats::from_bytes(b, "ood")?)?;
        }
        Ok(p)
    }

    /// The frame edge the input frames are given at and the frames are
    /// drawn at (Stage II's; Stage I alone: its own).
    pub fn resolution(&self) -> u32 {
        self.stage2.as_ref().map_or(self.stage1.cfg.clip.image_size, |s2| s2.cfg.vae.image_size) as u32
    }

    /// Starts a prediction: the prompt tokenized once (for Stage I and ψ),
    /// the frames encoded, the noise drawn from the seed.
    pub fn start(&self, req: &Request) -> Result<Run> {
        let (s1, tok) = (&self.stage1, &self.tokenizer);
        if !(2..=MAX_STATES).contains(&req.states) {
            return Err(Error::Invalid(format!("states must be between 2 and {MAX_STATES}, got {}", req.states)));
        }
        check_actions(&req.actions, req.states)?;
        let enc = tok.encode_prompt(req.prompt, s1.cfg.max_prompt_tokens)?;
        let images = frames_to_tensor(&req.frames, self.resolution() as usize)?;
        let actions = match (&req.boxes, &req.robot_states) {
            (None, None) => None,
            (boxes, states) => {
                let [b0, b1] = boxes.clone().unwrap_or_default();
                let state = |k: usize| states.map(|s| s[k]);
                Some([Action { boxes: b0, robot_state: state(0) }, Action { boxes: b1, robot_state: state(1) }])
            }
        };
        let mut psi_ms = 0.0;
        let stage2 = match self.stage2.as_ref().filter(|_| req.draw) {
            Some(s2) => {
                let steps = req.steps.unwrap_or(s2.cfg.steps);
                if !(1..=1000).contains(&steps) {
                    return Err(Error::Invalid(format!("steps must be between 1 and 1000, got {steps}")));
                }
                let ls = s2.cfg.vae.latent_size();
                let guidance = req.guidance.unwrap_or([s2.cfg.guidance_action, s2.cfg.guidance_text]);
                if guidance.iter().any(|g| !(g.is_finite() && (0.0..=20.0).contains(g))) {
                    return Err(Error::Invalid(format!("guidance scales must be between 0 and 20, got {guidance:?}")));
                }
                let ids = text_ids(s2, tok, req.prompt)?;
                let t0 = now_ms();
                let psi = self.psi_of(s2, &ids)?;
                psi_ms = now_ms() - t0;
                Some(Denoising {
                    psi: Some(psi),
                    text_ids: ids,
                    // one draw for every state: t = 2 and t = 3 get the same noise whatever the rollout's length
                    noise: gaussian_noise(req.seed, (req.states, s2.cfg.vae.latent_channels, ls, ls))?,
                    steps,
                    strength: s2.cfg.strength,
                    previews: req.previews,
                    guidance,
                })
            }
            None => None,
        };
        let spec = RunSpec { frames: Frames::Images(images), actions, first_masked: req.first_masked, prompt_ids: enc.ids, stage2,
                             sampling: req.sampling, states: req.states };
        let mut run = Run::new(s1, self.stage2.as_ref(), spec)?;
        run.times.input += psi_ms;
        run.overrides = req.actions.clone();
        run.prompt_truncated = enc.truncated;
        Ok(run)
    }

    /// ψ of the prompt ids `ids` (1, L): the last prompt's kept, any other encoded (and kept).
    fn psi_of(&self, s2: &StageTwo, ids: &Tensor) -> Result<Tensor> {
        let key: Vec<u32> = ids.flatten_all()?.to_vec1()?;
        let mut kept = self.psi.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((k, psi)) = kept.as_ref() {
            if *k == key {
                return Ok(psi.clone());
            }
        }
        let psi = s2.text.forward(ids)?.squeeze(0)?;
        *kept = Some((key, psi.clone()));
        Ok(psi)
    }

    /// [`Run::next`] with this pipeline's models.
    pub fn next(&self, run: &mut Run) -> Result<Option<Event>> {
        run.next(&self.stage1, self.stage2.as_ref())
    }

    /// A finished run's readable prediction and frames.
    pub fn finish(&self, run: Run) -> Result<FramePrediction> {
        let size = self.resolution() as usize;
        let truncated = run.prompt_truncated;
        let r = run.finish()?;
        let states = r.steps.into_iter().map(|o| self.state(o)).collect::<Result<Vec<_>>>()?;
        let (mut frames, mut rollout) = (None, Vec::new());
        if let Some(f) = r.frames {
            let mut all = (0..f.dim(0)?).map(|k| tensor_to_rgb(&f.narrow(0, k, 1)?)).collect::<Result<Vec<_>>>()?;
            rollout = all.split_off(2);
            let [a, b]: [Vec<u8>; 2] = all.try_into().map_err(|_| Error::Invalid("fewer than two frames were drawn".into()))?;
            frames = Some([a, b]);
        }
        Ok(FramePrediction { prediction: Prediction { states, prompt_truncated: truncated }, frames, rollout, size })
    }

    /// Stage I's readable prediction of one step.
    pub fn state(&self, o: StepOutput) -> Result<StatePrediction> {
        self.stage1.state_prediction(&self.tokenizer, o)
    }

    /// A whole prediction, run to its end; `on_step(frame, index, preview
    /// RGB)` after every denoising step (with previews on).
    pub fn predict(&self, req: &Request, mut on_step: impl FnMut(usize, usize, &[u8]) -> Result<()>) -> Result<FramePrediction> {
        let mut run = self.start(req)?;
        while let Some(ev) = self.next(&mut run)? {
            if let Event::Step { frame, index, preview: Some(p), .. } = &ev {
                on_step(*frame, *index, &tensor_to_rgb(p)?)?;
            }
        }
        self.finish(run)
    }
}

/// What the frames of a run are given as.
pub enum Frames {
    /// (2, 3, S, S) in [0, 1], oldest first.
    Images(Tensor),
    /// Stage I's pooled Φ_V features of t = 0 (`None`: a `[MASK]` frame) and
    /// t = 1 (Stage I alone; an evaluation computes them once an episode).
    Features([Option<Tensor>; 2]),
}

/// Stage II's part of a run.
#[derive(Debug, Clone)]
pub struct Denoising {
    /// ψ's input ids of the prompt (1, L) ([`text_ids`]).
    pub text_ids: Tensor,
    /// ψ of `text_ids` where the caller has it already (the pipeline keeps the
    /// last prompt's); `None`: encoded with the input.
    pub psi: Option<Tensor>,
    /// (2, C, s, s): each frame's starting noise.
    pub noise: Tensor,
    pub steps: usize,
    /// Image-to-image strength: the fraction of the schedule run from the noised z_n.
    pub strength: f64,
    /// Decode every step's predicted clean latent ([`Event::Step`]).
    pub previews: bool,
    /// Classifier-free guidance scales (action, text); 1: that condition unguided.
    pub guidance: [f64; 2],
}

/// A run's inputs below the request: tensors and ids.
pub struct RunSpec {
    pub frames: Frames,
    /// The two input frames' actions, or `None` (no history).
    pub actions: Option<[Action; 2]>,
    /// t = 0 is the `[MASK]` state (no frame, no action).
    pub first_masked: bool,
    /// Stage I's prompt ids (already cut to its `max_prompt_tokens`).
    pub prompt_ids: Vec<u32>,
    /// With Stage II: how its frames are drawn.
    pub stage2: Option<Denoising>,
    pub sampling: Sampling,
    /// States to predict (2: t = 2 and t = 3).
    pub states: usize,
}

/// What one [`Run::next`] did, with the milliseconds it took.
#[derive(Debug, Clone)]
pub enum Event {
    /// Stage I predicted the action and narration of frame `frame` (0: t = 2,
    /// 1: t = 3), with Stage II's conditions; [`Run::outputs`] holds it.
    Action { frame: usize, ms: f64 },
    /// One denoising step of frame `frame`, `index` of `total`, at diffusion
    /// model time `timestep` (DDPM's integer timestep, or σ·T for flow); with previews, the predicted clean frame decoded
    /// ((1, 3, S, S) in [0, 1]; [`tensor_to_rgb`] makes it bytes) and the
    /// milliseconds its decode took.
    Step { frame: usize, index: usize, total: usize, timestep: f64, ms: f64, preview: Option<Tensor>, decode_ms: f64 },
    /// Frame `frame` is drawn (its decode unless the last preview was it,
    /// and Φ_V of it for the next Stage I); [`Run::frames`] holds it.
    Frame { frame: usize, ms: f64 },
}

/// Milliseconds a run spent, by stage.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunTimes {
    /// Φ_V of the input frames, ψ (where the prompt is not the last one's), the first latent.
    pub input: f64,
    /// Stage I for both frames, with Stage II's conditions and Φ_V of the drawn t = 2.
    pub stage1: f64,
    /// Every denoising step (UNet and scheduler).
    pub denoise: f64,
    /// Decoding latents to images: the previews and the frames.
    pub decode: f64,
}

#[derive(Clone)]
struct Denoise {
    sched: Scheduler,
    ts: Vec<f64>,
    i: usize,
    x: Tensor,
    /// Every pass's C, box maps and z_n, batched: the full conditions first,
    /// then each guided condition's null ([`crate::model::stage2::Conditions`]).
    cond: Tensor,
    maps: Option<Tensor>,
    z_last: Tensor,
    scales: Vec<f64>,
}

#[derive(Clone)]
enum Phase {
    Stage1,
    Denoise(Box<Denoise>),
    Decode(Tensor),
    Done,
}

/// Stage II's state between frames.
#[derive(Clone)]
struct Drawing {
    spec: Denoising,
    psi: Tensor,
    zeros: Tensor,
    /// z_n: E(v_1) for t = 2 (encoded once, with the input), then t = 2's
    /// sampled latent itself for t = 3 (no decode-encode round trip).
    z_last: Tensor,
    /// The frame before the one being drawn (v_1, then the drawn t = 2): a
    /// composite decoder lays its frame over it.
    last_image: Tensor,
    frames: Vec<Tensor>,
    /// The last step's preview, which is the frame itself (DDIM's last step
    /// returns x0), kept so the frame is not decoded twice.
    last_preview: Option<Tensor>,
}

/// Algorithm 1 as a state machine (see the module docs). A clone shares
/// its tensors (candle's are reference-counted): a run cloned before its
/// first Stage I step keeps the encoded input, so another action can be
/// drawn from it without encoding the frames again ([`Run::with_actions`]).
#[derive(Clone)]
pub struct Run {
    prompt_ids: Vec<u32>,
    sampling: Sampling,
    /// The two states Stage I reads next: features, action vectors, digits.
    feats: [Option<Tensor>; 2],
    acts: [Option<[f32; ACTION_DIM]>; 2],
    digits: [Option<[u32; TEXT_DIGITS]>; 2],
    frame: usize,
    phase: Phase,
    outs: Vec<StepOutput>,
    drawing: Option<Drawing>,
    steer: Option<[f32; 2]>,
    /// Boxes acted with in place of Stage I's, per state (`None`: Stage I's
    /// own): Stage II draws that action and the next state reads it; Stage
    /// I's narration, hidden states and robot state stay its own.
    overrides: Vec<Option<Vec<BBox>>>,
    states: usize,
    times: RunTimes,
    prompt_truncated: bool,
    /// The input frames' Φ_V descriptions ([`crate::model::ood::describe`]; the `[MASK]` frame's not).
    described: Vec<Vec<f32>>,
    /// Stage I's output for t = 2, known already (a run redrawn under
    /// other actions: t = 2's Stage I reads only the input, which is the same).
    known_first: Option<StepOutput>,
    own_first: Option<StepOutput>,
}

impl Run {
    /// Starts a run of `s1` and, with `spec.stage2`, `s2` (which must then be given).
    pub fn new(s1: &StageOne, s2: Option<&StageTwo>, spec: RunSpec) -> Result<Self> {
        let t0 = now_ms();
        let c = &s1.cfg;
        let RunSpec { frames, actions, first_masked, prompt_ids, stage2, sampling, states } = spec;
        if states < 2 {
            return Err(Error::Invalid(format!("a run predicts at least 2 states, not {states}")));
        }
        if let Some(d) = &stage2 {
            if d.noise.dim(0)? < states {
                return Err(Error::Invalid(format!("noise for {} frames, {states} states to draw", d.noise.dim(0)?)));
            }
        }
        let s2 = match (&stage2, s2) {
            (Some(_), Some(s2)) => Some(s2),
            (Some(_), None) => return Err(Error::Invalid("a run that draws frames needs the Stage II model".into())),
            (None, _) => None,
        };
        if s2.is_some() && (c.states != 2 || c.action_mode != ActionMode::Embedding) {
            return Err(Error::Invalid("frame prediction needs the CoSMo Stage I with action embeddings".into()));
        }
        if let Some(a) = &actions {
            a[0].validate()?;
            a[1].validate()?;
        }
        let acts = match &actions {
            Some(a) => [(!first_masked).then(|| a[0].vector(c)), Some(a[1].vector(c))],
            None => [None, None],
        };
        let digits = match &actions {
            Some(a) => [a[0].boxes.first().map(box_digits), a[1].boxes.first().map(box_digits)],
            None => [None, None],
        };
        let mut described = Vec::new();
        let (feats, drawing) = match (frames, s2, stage2) {
            (Frames::Images(images), Some(s2), Some(spec)) => {
                if spec.steps == 0 {
                    return Err(Error::Invalid("the number of denoising steps must be at least 1".into()));
                }
                // (2, K, Cv) at the conditioner's pooling, which Stage I pools again if it reads fewer tokens
                let f = s1.features_at(&at_size(&images, c.clip.image_size)?, s2.cfg.cond.vision_pool)?;
                let last_image = images.narrow(0, 1, 1)?;
                let drawing = Drawing {
                    psi: match &spec.psi {
                        Some(psi) => psi.clone(),
                        None => s2.text.forward(&spec.text_ids)?.squeeze(0)?,
                    },
                    zeros: f.get(1)?.zeros_like()?,
                    z_last: s2.vae.encode(&last_image)?,
                    last_image,
                    frames: Vec::new(),
                    last_preview: None,
                    spec,
                };
                described = describe(&f)?;
                ([(!first_masked).then(|| f.get(0)).transpose()?, Some(f.get(1)?)], Some(drawing))
            }
            (Frames::Images(images), None, None) => {
                let f = s1.features(&at_size(&images, c.clip.image_size)?)?;
                described = describe(&f)?;
                ([(!first_masked).then(|| f.get(0)).transpose()?, Some(f.get(1)?)], None)
            }
            (Frames::Features([f0, f1]), None, None) => ([f0.filter(|_| !first_masked), f1], None),
            (Frames::Features(_), _, _) => return Err(Error::Invalid("drawing frames needs the input frames, not their features".into())),
            _ => unreachable!("stage2 and its model are both given or both absent"),
        };
        if first_masked && described.len() == 2 {
            described.remove(0);
        }
        let times = RunTimes { input: now_ms() - t0, ..RunTimes::default() };
        Ok(Run { prompt_ids, sampling, feats, acts, digits, frame: 0, phase: Phase::Stage1, outs: Vec::new(), drawing, steer: None,
                 overrides: Vec::new(), states,
                 times, prompt_truncated: false, described, known_first: None, own_first: None })
    }

    /// Moves Stage I's predicted boxes of t = 2 by `(dx, dy)` (normalized,
    /// clamped to the frame) before Stage II draws t = 2: the steering test,
    /// which checks that the drawn gripper follows the action condition.
    pub fn steer(&mut self, shift: [f32; 2]) {
        self.steer = Some(shift);
    }

    /// The same run acting with `actions` (per predicted state, `None`:
    /// Stage I's own boxes) in place of this one's: a counterfactual action
    /// drawn from the input this run encoded (shared, not encoded again). The
    /// run must not have started (cloned before its first [`Run::next`]).
    /// `first`: Stage I's own output for t = 2 from a run of the same input
    /// (before any action of its own was applied), which is then not computed again.
    pub fn with_actions(&self, actions: &[Option<Vec<BBox>>], first: Option<StepOutput>) -> Result<Run> {
        if self.frame != 0 || !self.outs.is_empty() || !matches!(self.phase, Phase::Stage1) {
            return Err(Error::Invalid("a run that has started cannot be given other actions".into()));
        }
        check_actions(actions, self.states)?;
        Ok(Run { overrides: actions.to_vec(), times: RunTimes::default(), known_first: first, ..self.clone() })
    }

    /// The same run drawn from another seed's starting noise: another
    /// future of the same input (the page's Try again and futures), its
    /// encoding shared, not computed again. The run must not have started.
    /// `first`: as for [`Run::with_actions`]. Only for a greedy Stage I (a
    /// sampling one takes its own seed from its request: start that again).
    pub fn reseeded(&self, seed: u64, first: Option<StepOutput>) -> Result<Run> {
        if self.frame != 0 || !self.outs.is_empty() || !matches!(self.phase, Phase::Stage1) {
            return Err(Error::Invalid("a run that has started cannot be given another seed".into()));
        }
        if !matches!(self.sampling, Sampling::Greedy) {
            return Err(Error::Invalid("a run whose Stage I samples takes its seed from its request; start it again".into()));
        }
        let mut run = Run { times: RunTimes::default(), known_first: first, ..self.clone() };
        if let Some(d) = run.drawing.as_mut() {
            d.spec.noise = gaussian_noise(seed, d.spec.noise.dims4()?)?;
        }
        Ok(run)
    }

    /// Whether every step's preview is decoded ([`Event::Step`]'s `preview`);
    /// off, only the frames are (a redraw the page shows whole).
    pub fn set_previews(&mut self, on: bool) {
        if let Some(d) = self.drawing.as_mut() {
            d.spec.previews = on;
        }
    }

    /// Stage I's own output for t = 2 as it came out of Stage I (before
    /// steering or an action override), once the run has made it.
    pub fn own_first(&self) -> Option<&StepOutput> {
        self.own_first.as_ref()
    }

    /// The input frames' Φ_V descriptions, what the out-of-domain check
    /// reads (empty for a run given features, not frames).
    pub fn described(&self) -> &[Vec<f32>] {
        &self.described
    }

    /// States this run predicts (2: t = 2 and t = 3).
    pub fn n_states(&self) -> usize {
        self.states
    }

    /// Denoising steps per frame (0 without Stage II).
    pub fn steps_per_frame(&self) -> usize {
        self.drawing.as_ref().map_or(0, |d| scheduler_steps(d.spec.steps, d.spec.strength))
    }

    /// Stage I's outputs so far (t = 2, then t = 3).
    pub fn outputs(&self) -> &[StepOutput] {
        &self.outs
    }

    /// The frames drawn so far, each (1, 3, S, S) in [0, 1].
    pub fn frames(&self) -> &[Tensor] {
        self.drawing.as_ref().map_or(&[], |d| &d.frames)
    }

    /// Milliseconds spent so far, by stage.
    pub fn times(&self) -> RunTimes {
        self.times
    }

    /// The prompt was longer than Stage I reads and was cut.
    pub fn prompt_truncated(&self) -> bool {
        self.prompt_truncated
    }

    /// The two states Stage I reads now, as many as it reads (the last one for the no-CoSMo ablation).
    fn states(&self, s1: &StageOne) -> Vec<StateInput> {
        let all: Vec<StateInput> = (0..2)
            .map(|s| StateInput { features: self.feats[s].clone(), action: self.acts[s], digits: self.digits[s] })
            .collect();
        all[2 - s1.cfg.states.min(2)..].to_vec()
    }

    /// Does the next unit of work; `None` once both frames are predicted.
    pub fn next(&mut self, s1: &StageOne, s2: Option<&StageTwo>) -> Result<Option<Event>> {
        let f = self.frame;
        let t0 = now_ms();
        let ms = || now_ms() - t0;
        match std::mem::replace(&mut self.phase, Phase::Done) {
            Phase::Done => Ok(None),
            Phase::Stage1 => {
                let sampling = match self.sampling {
                    Sampling::Seeded { seed, temperature } => Sampling::Seeded { seed: seed.wrapping_add(f as u64), temperature },
                    g => g,
                };
                let mut out = match (f, self.known_first.take()) {
                    (0, Some(o)) => o,
                    _ => s1.step(&self.states(s1), &self.prompt_ids, sampling)?,
                };
                if f == 0 {
                    self.own_first = Some(out.clone());
                }
                if let (0, Some([dx, dy])) = (f, self.steer) {
                    for b in 0..N_BOXES {
                        for (k, d) in [dx, dy, dx, dy].into_iter().enumerate() {
                            out.action[4 * b + k] = (out.action[4 * b + k] + d).clamp(0.0, 1.0);
                        }
                    }
                }
                if let Some(Some(boxes)) = self.overrides.get(f) {
                    for b in 0..N_BOXES {
                        let given = boxes.get(b);
                        out.action[4 * b..4 * b + 4].copy_from_slice(&given.copied().unwrap_or([0.0; 4]));
                        out.action[4 * N_BOXES + b] = if given.is_some() { 1.0 } else { 0.0 };
                    }
                    if out.digits.is_some() {
                        out.digits = boxes.first().map(box_digits); // text mode: the next state reads the digits
                    }
                }
                match (&self.drawing, s2) {
                    (Some(d), Some(s2)) => {
                        let c = s2.guided_conditions(s1, &self.feats, &d.zeros, &d.psi, &self.acts, &out, d.spec.guidance)?;
                        let k = 1 + c.guide.len();
                        let cond = Tensor::cat(&[&c.cond].into_iter().chain(c.guide.iter().map(|g| &g.1)).collect::<Vec<_>>(), 0)?;
                        let maps = match &c.maps {
                            Some(m) => Some(Tensor::cat(&[m].into_iter().chain(c.guide.iter().filter_map(|g| g.2.as_ref())).collect::<Vec<_>>(), 0)?),
                            None => None,
                        };
                        let z_last = if k == 1 { d.z_last.clone() } else { d.z_last.repeat((k, 1, 1, 1))? };
                        let mut sched = Scheduler::new(s2.cfg.scheduler.clone())?;
                        let ts = sched.set_timesteps(d.spec.steps, d.spec.strength)?.to_vec();
                        let x = sched.add_noise(&d.z_last, &d.spec.noise.narrow(0, f, 1)?, ts[0])?;
                        let scales = c.guide.iter().map(|g| g.0).collect();
                        self.phase = Phase::Denoise(Box::new(Denoise { sched, ts, i: 0, x, cond, maps, z_last, scales }));
                    }
                    _ => {
                        // Stage I alone: t̂ = 2 enters the next step as a [MASK] frame with its predicted action
                        self.feats = [self.feats[1].take(), None];
                        self.acts = [self.acts[1], Some(out.action)];
                        self.digits = [self.digits[1], out.digits];
                        self.frame += 1;
                        self.phase = if self.frame == self.states { Phase::Done } else { Phase::Stage1 };
                    }
                }
                self.outs.push(out);
                let ms = ms();
                self.times.stage1 += ms;
                Ok(Some(Event::Action { frame: f, ms }))
            }
            Phase::Denoise(mut dn) => {
                let (s2, d) = drawing(s2, &mut self.drawing)?;
                let (i, t) = (dn.i, dn.ts[dn.i]);
                let k = 1 + dn.scales.len();
                let xs = if k == 1 { dn.x.clone() } else { dn.x.repeat((k, 1, 1, 1))? };
                let o = s2.unet.forward(&xs, &vec![t as f32; k], &dn.cond, Some(&dn.z_last), dn.maps.as_ref())?;
                // classifier-free guidance: out_c + Σ (scale − 1)(out_c − out_null)
                let full = o.narrow(0, 0, 1)?;
                let mut out = full.clone();
                for (j, scale) in dn.scales.iter().enumerate() {
                    out = (out + ((&full - o.narrow(0, j + 1, 1)?)? * (scale - 1.0))?)?;
                }
                let (next, x0) = dn.sched.step(&out, t, &dn.x)?;
                let total = dn.ts.len();
                dn.i += 1;
                let last = dn.i == total;
                self.phase = if last { Phase::Decode(next) } else {
                    dn.x = next;
                    Phase::Denoise(dn)
                };
                let step_ms = ms();
                self.times.denoise += step_ms;
                let (mut preview, mut decode_ms) = (None, 0.0);
                if d.spec.previews || last {
                    // the last step's clean estimate is the frame, previews or not (the step lands on it)
                    let t1 = now_ms();
                    // a composite decoder draws over the frame before and reads the latents' change since it
                    let img = s2.vae.decode_over(&x0, Some((&d.last_image, &d.z_last)))?;
                    if last {
                        d.last_preview = Some(img.clone());
                    }
                    preview = d.spec.previews.then_some(img);
                    decode_ms = now_ms() - t1;
                    self.times.decode += decode_ms;
                }
                Ok(Some(Event::Step { frame: f, index: i, total, timestep: t, ms: step_ms, preview, decode_ms }))
            }
            Phase::Decode(z) => {
                let (s2, d) = drawing(s2, &mut self.drawing)?;
                let t1 = now_ms();
                let frame = match d.last_preview.take() {
                    Some(img) => img,
                    None => s2.vae.decode_over(&z, Some((&d.last_image, &d.z_last)))?,
                };
                self.times.decode += now_ms() - t1;
                let out = self.outs.last().ok_or_else(|| Error::Invalid("Stage I has not run".into()))?;
                let t2 = now_ms();
                if f + 1 < self.states {
                    // Φ_V of the drawn frame is the next Stage I's input; after the last frame there is none
                    let f2 = s1.features_at(&at_size(&frame, s1.cfg.clip.image_size)?, s2.cfg.cond.vision_pool)?.get(0)?;
                    self.feats = [self.feats[1].take(), Some(f2)];
                }
                self.times.stage1 += now_ms() - t2;
                self.acts = [self.acts[1], Some(out.action)];
                self.digits = [self.digits[1], out.digits];
                d.z_last = z;
                d.last_image = frame.clone();
                d.frames.push(frame);
                self.frame += 1;
                self.phase = if self.frame == self.states { Phase::Done } else { Phase::Stage1 };
                Ok(Some(Event::Frame { frame: f, ms: ms() }))
            }
        }
    }

    /// Runs to the end.
    pub fn run_to_end(&mut self, s1: &StageOne, s2: Option<&StageTwo>) -> Result<()> {
        while self.next(s1, s2)?.is_some() {}
        Ok(())
    }

    /// The finished run (an error before both states are predicted).
    pub fn finish(self) -> Result<Rollout> {
        if self.outs.len() != self.states || !matches!(self.phase, Phase::Done) {
            return Err(Error::Invalid(format!("the run has predicted {} of its {} states", self.outs.len(), self.states)));
        }
        let frames = match self.drawing {
            Some(d) => Some(Tensor::cat(&d.frames, 0)?),
            None => None,
        };
        Ok(Rollout { steps: self.outs, frames })
    }
}

/// Action overrides: at most one per predicted state, each a valid set of boxes.
fn check_actions(actions: &[Option<Vec<BBox>>], states: usize) -> Result<()> {
    if actions.len() > states {
        return Err(Error::Invalid(format!("{} action overrides for {} predicted states", actions.len(), states)));
    }
    for b in actions.iter().flatten() {
        Action { boxes: b.clone(), robot_state: None }.validate()?;
    }
    Ok(())
}

/// The Stage II model and the run's drawing state (an error without the model).
fn drawing<'s, 'd>(s2: Option<&'s StageTwo>, d: &'d mut Option<Drawing>) -> Result<(&'s StageTwo, &'d mut Drawing)> {
    match (s2, d.as_mut()) {
        (Some(s2), Some(d)) => Ok((s2, d)),
        _ => Err(Error::Invalid("this run draws frames: give it the Stage II model".into())),
    }
}

/// Images (b, 3, S, S) at edge `size`: themselves, or averaged over k x k
/// blocks where S = k·size (the dataset's smaller frames are such means of
/// its larger ones).
pub fn at_size(images: &Tensor, size: usize) -> Result<Tensor> {
    let s = images.dim(3)?;
    if s == size {
        return Ok(images.clone());
    }
    if size == 0 || s % size != 0 {
        return Err(Error::Invalid(format!("{s}x{s} frames cannot be averaged down to {size}x{size}")));
    }
    Ok(images.avg_pool2d(s / size)?)
}

/// How many steps a frame takes for `steps` and `strength`.
pub fn scheduler_steps(steps: usize, strength: f64) -> usize {
    ((steps as f64 * strength).ceil() as usize).clamp(1, steps.max(1))
}

/// Stage I's outputs for t = 2 and t = 3 and, with Stage II, the frames.
pub struct Rollout {
    /// Stage I's output for each predicted state (t = 2, t = 3, …).
    pub steps: Vec<StepOutput>,
    /// (states, 3, S, S) in [0, 1].
    pub frames: Option<Tensor>,
}

/// (1, 3, S, S) in [0, 1] -> (S, S, 3) RGB bytes.
pub fn tensor_to_rgb(img: &Tensor) -> Result<Vec<u8>> {
    let t = (img.squeeze(0)?.permute((1, 2, 0))?.clamp(0.0, 1.0)? * 255.0)?.round()?;
    Ok(t.flatten_all()?.to_vec1::<f32>()?.into_iter().map(|v| v as u8).collect())
}

/// Stage I's readable predictions and, with Stage II, the frames for t = 2 and t = 3.
pub struct FramePrediction {
    pub prediction: Prediction,
    /// (S, S, 3) RGB frames for t = 2 and t = 3.
    pub frames: Option<[Vec<u8>; 2]>,
    /// A rollout's frames past t = 3 (t = 4, …), as `frames`.
    pub rollout: Vec<Vec<u8>>,
    pub size: usize,
}

/// ψ's input ids of a prompt (1, L): `[BOS]` ids `[EOS]`, padded, cut to fit.
pub fn text_ids(s2: &StageTwo, tok: &TextTokenizer, prompt: &str) -> Result<Tensor> {
    let clip = &s2.cfg.clip;
    let mut ids = tok.encode(prompt)?;
    ids.truncate(clip.max_text_len - 2);
    let mut row = vec![clip.bos_id];
    row.extend(&ids);
    row.push(clip.eos_id);
    row.resize(clip.max_text_len, clip.pad_id);
    Ok(Tensor::from_vec(row, (1, clip.max_text_len), &Device::Cpu)?)
}
