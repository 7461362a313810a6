//! The whole Ego-PM prediction, Algorithm 1 at inference: Stage I predicts
//! the action and narration of t = 2, Stage II draws frame t = 2, Stage I
//! predicts t = 3 from (t = 1, t̂ = 2) with the drawn frame, Stage II draws
//! t = 3. Mirror: `train/pipeline.py` (whose doc comment lists Stage II's
//! inputs). The loop lives here, not in the networks; `on_step` sees every
//! denoising step's predicted clean latent, decoded, so a viewer can stream it.

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::stage1::{Action, ActionMode, StageOne, StateInput, StepOutput};
use crate::stage2::StageTwo;

/// One denoising step, as the callback sees it.
pub struct FrameStep<'a> {
    /// 0 for t = 2, 1 for t = 3.
    pub frame: usize,
    /// Step index and diffusion timestep.
    pub index: usize,
    pub timestep: usize,
    /// The predicted clean frame at this step, decoded: (1, 3, S, S) in [0, 1].
    pub preview: &'a Tensor,
}

/// Stage I's outputs and Stage II's frames for t = 2 and t = 3.
pub struct FrameRollout {
    pub steps: [StepOutput; 2],
    /// (2, 3, S, S) in [0, 1].
    pub frames: Tensor,
}

/// What one [`FrameRun::next`] call did.
#[derive(Debug, Clone)]
pub enum RunEvent {
    /// Stage I predicted the action and narration of frame `frame`
    /// (0: t = 2, 1: t = 3); [`FrameRun::outputs`] holds it.
    Action { frame: usize },
    /// One denoising step of frame `frame`: `index` of `total`, at diffusion
    /// timestep `timestep`, with the predicted clean latent `x0` (1, C, s, s).
    Step { frame: usize, index: usize, total: usize, timestep: usize, x0: Tensor },
    /// Frame `frame` is drawn; [`FrameRun::frames`] holds it.
    Frame { frame: usize },
}

struct Denoise {
    sched: crate::scheduler::Scheduler,
    ts: Vec<usize>,
    i: usize,
    x: Tensor,
    z_last: Tensor,
    cond: Tensor,
    maps: Option<Tensor>,
}

enum Phase {
    Stage1,
    Denoise(Box<Denoise>),
    Decode(Tensor),
    Done,
}

/// Algorithm 1 at inference as a state machine: each [`FrameRun::next`]
/// does one unit of work (Stage I for a frame, one denoising step, one
/// decode), so a caller can stream every step and stop between any two
/// (the browser worker yields to its message loop there, which is how a
/// cancel gets through). [`rollout_frames`] drives it to the end.
pub struct FrameRun {
    prompt_ids: Vec<u32>,
    psi: Tensor,
    noise: Tensor,
    steps: usize,
    strength: f64,
    state_feats: [Option<Tensor>; 2],
    acts: [Option<[f32; crate::stage1::ACTION_DIM]>; 2],
    zeros: Tensor,
    /// z_n: E(v_1) for t = 2 (encoded once, with the input), then t = 2's
    /// sampled latent itself for t = 3 (no decode-encode round trip).
    z_last: Tensor,
    /// The frame before the one being drawn (v_1, then the drawn t = 2): a
    /// composite decoder lays its frame over it.
    last_image: Tensor,
    frame: usize,
    phase: Phase,
    outs: Vec<StepOutput>,
    frames: Vec<Tensor>,
    steer: Option<[f32; 2]>,
    /// The last step's preview, which is the frame itself (DDIM's last step
    /// returns x0), kept so the frame is not decoded twice.
    last_preview: Option<Tensor>,
}

impl FrameRun {
    /// Starts a run; the arguments are those of [`rollout_frames`].
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        s1: &StageOne,
        s2: &StageTwo,
        images: &Tensor,
        actions: Option<[Action; 2]>,
        first_masked: bool,
        prompt_ids: &[u32],
        text_ids: &Tensor,
        noise: &Tensor,
        steps: usize,
        strength: f64,
    ) -> Result<Self> {
        let c = &s1.cfg;
        if c.states != 2 || c.action_mode != ActionMode::Embedding {
            return Err(Error::Invalid("frame prediction needs the CoSMo Stage I with action embeddings".into()));
        }
        if steps == 0 {
            return Err(Error::Invalid("the number of denoising steps must be at least 1".into()));
        }
        // (2, K, Cv) at the conditioner's pooling, which Stage I pools again if it reads fewer tokens
        let feats = s1.features_at(images, s2.cfg.cond.vision_pool)?;
        let psi = s2.text.forward(text_ids)?.squeeze(0)?;
        let acts = match &actions {
            Some(a) => {
                a[0].validate()?;
                a[1].validate()?;
                [(!first_masked).then(|| a[0].vector(c)), Some(a[1].vector(c))]
            }
            None => [None, None],
        };
        Ok(FrameRun {
            prompt_ids: prompt_ids.to_vec(),
            psi,
            noise: noise.clone(),
            steps,
            strength,
            state_feats: [(!first_masked).then(|| feats.get(0)).transpose()?, Some(feats.get(1)?)],
            acts,
            zeros: feats.get(1)?.zeros_like()?,
            z_last: s2.vae.encode(&images.narrow(0, 1, 1)?)?,
            last_image: images.narrow(0, 1, 1)?,
            frame: 0,
            phase: Phase::Stage1,
            outs: Vec::new(),
            frames: Vec::new(),
            steer: None,
            last_preview: None,
        })
    }

    /// Moves Stage I's predicted boxes of t = 2 by `(dx, dy)` (normalized,
    /// clamped to the frame) before Stage II draws t = 2: the steering test,
    /// which checks that the drawn gripper follows the action condition.
    pub fn steer(&mut self, shift: [f32; 2]) {
        self.steer = Some(shift);
    }

    /// Denoising steps per frame.
    pub fn steps_per_frame(&self, s2: &StageTwo) -> usize {
        s2.scheduler_steps(self.steps, self.strength)
    }

    /// Stage I's outputs so far (t = 2, then t = 3).
    pub fn outputs(&self) -> &[StepOutput] {
        &self.outs
    }

    /// The frames drawn so far, each (1, 3, S, S) in [0, 1].
    pub fn frames(&self) -> &[Tensor] {
        &self.frames
    }

    /// A step's predicted clean latent decoded to an image (1, 3, S, S): what
    /// a viewer streams. After the last step of a frame this is the frame,
    /// and the run reuses it instead of decoding it again.
    pub fn preview(&mut self, s2: &StageTwo, x0: &Tensor) -> Result<Tensor> {
        // a composite decoder draws over the frame before and reads the latents' change since it
        let img = s2.vae.decode_over(x0, Some((&self.last_image, &self.z_last)))?;
        if matches!(self.phase, Phase::Decode(_)) {
            self.last_preview = Some(img.clone());
        }
        Ok(img)
    }

    /// Does the next unit of work; `None` once both frames are drawn.
    pub fn next(&mut self, s1: &StageOne, s2: &StageTwo) -> Result<Option<RunEvent>> {
        let f = self.frame;
        match std::mem::replace(&mut self.phase, Phase::Done) {
            Phase::Done => Ok(None),
            Phase::Stage1 => {
                let states: Vec<StateInput> = (0..2)
                    .map(|s| StateInput { features: self.state_feats[s].clone(), action: self.acts[s], digits: None })
                    .collect();
                let mut out = s1.step(&states, &self.prompt_ids, crate::stage1::Sampling::Greedy)?;
                if let (0, Some([dx, dy])) = (f, self.steer) {
                    for b in 0..crate::stage1::N_BOXES {
                        for (k, d) in [dx, dy, dx, dy].into_iter().enumerate() {
                            out.action[4 * b + k] = (out.action[4 * b + k] + d).clamp(0.0, 1.0);
                        }
                    }
                }
                let mut slots = Vec::new();
                for a in &self.acts {
                    slots.push(s1.slot_embedding(a.as_ref())?);
                }
                slots.push(s1.slot_embedding(Some(&out.action))?);
                let width = s1.cfg.width;
                let mut ta: Vec<f32> = out.text_embedding.iter().flatten().copied().collect();
                ta.extend(&out.action_embedding);
                let ta = Tensor::from_vec(ta, (out.text_embedding.len() + 1, width), &Device::Cpu)?;
                let vis = Tensor::stack(
                    &[
                        self.state_feats[0].clone().unwrap_or(self.zeros.clone()),
                        self.state_feats[1].clone().unwrap_or(self.zeros.clone()),
                    ],
                    0,
                )?;
                let cond = s2.cond.forward(&vis, &self.psi, &ta, &Tensor::stack(&slots, 0)?)?;
                let z_last = self.z_last.clone();
                let maps = s2.box_maps(self.acts[1].as_ref().map(|a| a.as_slice()), &out.action)?;
                let mut sched = crate::scheduler::Scheduler::new(s2.cfg.scheduler.clone())?;
                let ts = sched.set_timesteps(self.steps, self.strength)?.to_vec();
                let x = sched.add_noise(&z_last, &self.noise.narrow(0, f, 1)?, ts[0])?;
                self.outs.push(out);
                self.phase = Phase::Denoise(Box::new(Denoise { sched, ts, i: 0, x, z_last, cond, maps }));
                Ok(Some(RunEvent::Action { frame: f }))
            }
            Phase::Denoise(mut d) => {
                let (i, t) = (d.i, d.ts[d.i]);
                let out = s2.unet.forward(&d.x, &[t as f32], &d.cond, Some(&d.z_last), d.maps.as_ref())?;
                let (next, x0) = d.sched.step(&out, t, &d.x)?;
                let total = d.ts.len();
                d.i += 1;
                self.phase = if d.i == total { Phase::Decode(next) } else {
                    d.x = next;
                    Phase::Denoise(d)
                };
                Ok(Some(RunEvent::Step { frame: f, index: i, total, timestep: t, x0 }))
            }
            Phase::Decode(z) => {
                let frame = match self.last_preview.take() {
                    Some(img) => img,
                    None => s2.vae.decode_over(&z, Some((&self.last_image, &self.z_last)))?,
                };
                let out = self.outs.last().ok_or_else(|| Error::Invalid("Stage I has not run".into()))?;
                if f + 1 < 2 {
                    // Φ_V of the drawn frame is the next Stage I's input; after the last frame there is none
                    let f2 = s1.features_at(&frame, s2.cfg.cond.vision_pool)?.get(0)?;
                    self.state_feats = [self.state_feats[1].take(), Some(f2)];
                }
                self.acts = [self.acts[1], Some(out.action)];
                self.z_last = z;
                self.last_image = frame.clone();
                self.frames.push(frame);
                self.frame += 1;
                self.phase = if self.frame == 2 { Phase::Done } else { Phase::Stage1 };
                Ok(Some(RunEvent::Frame { frame: f }))
            }
        }
    }

    /// The finished rollout (an error before both frames are drawn).
    pub fn finish(self) -> Result<FrameRollout> {
        if self.frames.len() != 2 {
            return Err(Error::Invalid("the run has not finished both frames".into()));
        }
        let steps: [StepOutput; 2] = self.outs.try_into().map_err(|_| Error::Invalid("two steps expected".into()))?;
        Ok(FrameRollout { steps, frames: Tensor::cat(&self.frames, 0)? })
    }
}

/// Predicts t = 2 and t = 3 with both stages.
///
/// `images`: (2, 3, S, S) in [0, 1], oldest first; `actions`: the two input
/// frames' actions or `None`; `first_masked`: t = 0 is the `[MASK]` state;
/// `text_ids`: ψ's ids of the prompt (1, L); `noise`: (2, C, s, s), the
/// starting noise of each frame.
#[allow(clippy::too_many_arguments)]
pub fn rollout_frames(
    s1: &StageOne,
    s2: &StageTwo,
    images: &Tensor,
    actions: Option<[Action; 2]>,
    first_masked: bool,
    prompt_ids: &[u32],
    text_ids: &Tensor,
    noise: &Tensor,
    steps: usize,
    strength: f64,
    mut on_step: impl FnMut(FrameStep) -> Result<()>,
) -> Result<FrameRollout> {
    let mut run = FrameRun::new(s1, s2, images, actions, first_masked, prompt_ids, text_ids, noise, steps, strength)?;
    while let Some(ev) = run.next(s1, s2)? {
        if let RunEvent::Step { frame, index, timestep, x0, .. } = ev {
            let preview = run.preview(s2, &x0)?;
            on_step(FrameStep { frame, index, timestep, preview: &preview })?;
        }
    }
    run.finish()
}

/// Standard normal noise from a seed (splitmix64 and Box-Muller), the same
/// on every platform, so a seed names one prediction natively and in wasm.
pub fn gaussian_noise(seed: u64, shape: (usize, usize, usize, usize)) -> Result<Tensor> {
    let n = shape.0 * shape.1 * shape.2 * shape.3;
    let mut state = seed ^ 0x5DEE_CE66_D1CE_4E5B;
    let mut uniform = || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (((z ^ (z >> 31)) >> 11) as f64 + 0.5) / (1u64 << 53) as f64 // in (0, 1)
    };
    let mut v = Vec::with_capacity(n + 1);
    while v.len() < n {
        let (u1, u2) = (uniform(), uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        v.push((r * (std::f64::consts::TAU * u2).cos()) as f32);
        v.push((r * (std::f64::consts::TAU * u2).sin()) as f32);
    }
    v.truncate(n);
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

/// (1, 3, S, S) in [0, 1] -> (S, S, 3) RGB bytes.
pub fn tensor_to_rgb(img: &Tensor) -> Result<Vec<u8>> {
    let t = (img.squeeze(0)?.permute((1, 2, 0))?.clamp(0.0, 1.0)? * 255.0)?.round()?;
    Ok(t.flatten_all()?.to_vec1::<f32>()?.into_iter().map(|v| v as u8).collect())
}

/// Stage I's readable predictions and Stage II's frames for t = 2 and t = 3.
pub struct FramePrediction {
    pub prediction: crate::stage1::Prediction,
    /// (S, S, 3) RGB frames for t = 2 and t = 3.
    pub frames: [Vec<u8>; 2],
    pub size: usize,
}

/// ψ's input ids of a prompt (1, L): `[BOS]` ids `[EOS]`, padded, cut to fit.
pub fn text_ids(s2: &StageTwo, tok: &crate::tokenizer::TextTokenizer, prompt: &str) -> Result<Tensor> {
    let clip = &s2.cfg.clip;
    let mut ids = tok.encode(prompt)?;
    ids.truncate(clip.max_text_len - 2);
    let mut row = vec![clip.bos_id];
    row.extend(&ids);
    row.push(clip.eos_id);
    row.resize(clip.max_text_len, clip.pad_id);
    Ok(Tensor::from_vec(row, (1, clip.max_text_len), &Device::Cpu)?)
}

/// A whole prediction from frame bytes ((S, S, 3) u8 at the model's
/// resolution), boxes and a prompt, with the starting noise drawn from
/// `seed`, run one unit of work at a time ([`FrameRun`]); the CLI and the
/// browser worker both drive it.
pub struct PredictRun {
    pub run: FrameRun,
    prompt_truncated: bool,
    size: usize,
}

impl PredictRun {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        s1: &StageOne,
        s2: &StageTwo,
        tok: &crate::tokenizer::TextTokenizer,
        frames: [&[u8]; 2],
        boxes: Option<[Vec<[f32; 4]>; 2]>,
        prompt: &str,
        steps: usize,
        seed: u64,
    ) -> Result<Self> {
        s1.check_tokenizer(tok)?;
        if prompt.trim().is_empty() {
            return Err(Error::Invalid("the prompt is empty; say what the hand should do".into()));
        }
        let size = s1.cfg.clip.image_size;
        if s2.cfg.vae.image_size != size {
            return Err(Error::Invalid(format!("Stage II draws {}x{0} frames, Stage I reads {size}x{size}", s2.cfg.vae.image_size)));
        }
        let enc = tok.encode_prompt(prompt, s1.cfg.max_prompt_tokens)?;
        let text_ids = text_ids(s2, tok, prompt)?;
        let images = crate::clip::frames_to_tensor(&frames, size)?;
        let actions = boxes.map(|[a, b]| [Action { boxes: a, robot_state: None }, Action { boxes: b, robot_state: None }]);
        let ls = s2.cfg.vae.latent_size();
        let noise = gaussian_noise(seed, (2, s2.cfg.vae.latent_channels, ls, ls))?;
        let run = FrameRun::new(s1, s2, &images, actions, false, &enc.ids, &text_ids, &noise, steps, s2.cfg.strength)?;
        Ok(PredictRun { run, prompt_truncated: enc.truncated, size })
    }

    /// See [`FrameRun::next`].
    pub fn next(&mut self, s1: &StageOne, s2: &StageTwo) -> Result<Option<RunEvent>> {
        self.run.next(s1, s2)
    }

    /// Stage I's readable prediction of a frame Stage I has run for.
    pub fn state(&self, s1: &StageOne, tok: &crate::tokenizer::TextTokenizer, frame: usize) -> Result<crate::stage1::StatePrediction> {
        let o = self.run.outputs().get(frame).ok_or_else(|| Error::Invalid(format!("Stage I has not run for frame {frame}")))?;
        s1.state_prediction(tok, o.clone())
    }

    pub fn finish(self, s1: &StageOne, tok: &crate::tokenizer::TextTokenizer) -> Result<FramePrediction> {
        let r = self.run.finish()?;
        let [o1, o2] = r.steps;
        let states = vec![s1.state_prediction(tok, o1)?, s1.state_prediction(tok, o2)?];
        let f2 = tensor_to_rgb(&r.frames.narrow(0, 0, 1)?)?;
        let f3 = tensor_to_rgb(&r.frames.narrow(0, 1, 1)?)?;
        Ok(FramePrediction {
            prediction: crate::stage1::Prediction { states, prompt_truncated: self.prompt_truncated },
            frames: [f2, f3],
            size: self.size,
        })
    }
}

/// [`PredictRun`] to the end; `on_step(frame, index, timestep, preview RGB)`
/// after every denoising step.
#[allow(clippy::too_many_arguments)]
pub fn predict_frames(
    s1: &StageOne,
    s2: &StageTwo,
    tok: &crate::tokenizer::TextTokenizer,
    frames: [&[u8]; 2],
    boxes: Option<[Vec<[f32; 4]>; 2]>,
    prompt: &str,
    steps: usize,
    seed: u64,
    mut on_step: impl FnMut(usize, usize, usize, &[u8]) -> Result<()>,
) -> Result<FramePrediction> {
    let mut run = PredictRun::new(s1, s2, tok, frames, boxes, prompt, steps, seed)?;
    while let Some(ev) = run.next(s1, s2)? {
        if let RunEvent::Step { frame, index, timestep, x0, .. } = ev {
            let preview = run.run.preview(s2, &x0)?;
            on_step(frame, index, timestep, &tensor_to_rgb(&preview)?)?;
        }
    }
    run.finish(s1, tok)
}
