//! Stage I: explicit action modeling with Consecutive State Modeling (paper,
//! Method, "Stage I", "Consecutive State Modeling", Appendix Algorithm 1).
//! Mirror: `train/model/stage1/__init__.py`; the module tree is the weight names.
//!
//! A state is a frame and the hand action at that frame. The decoder-only
//! transformer reads a fixed layout:
//!
//! ```text
//! [BOS]
//! per input state:  <STATE> <IMG> F(v) x K </IMG> <ACT>+Φ_A(a) </STATE>
//! <PROMPT> prompt ids, [PAD] up to max_prompt_tokens
//! <NARR> narration of the next action ... <ACT>
//! ```
//!
//! - Φ_V (`vision`) is the frozen CLIP vision encoder; its tokens are
//!   reduced to K = 1 + (grid / vision_pool)² (class token + average-pooled
//!   patch grid) and projected by F (`proj`).
//! - Φ_A (`act_enc`) embeds an action (hand boxes, presence, robot state)
//!   into a state's `<ACT>` slot; the decoder (`act_dec`) reads the hidden
//!   state at the generated `<ACT>` that closes the narration and returns the
//!   next state's action.
//! - `[MASK]`: a state with no frame (t = 0 without history, or the
//!   predicted t = 2 before Stage II draws it) has the `[MASK]` embedding in
//!   its vision slots; a state without boxes has it in its action slot.
//! - CoSMo (`states = 2`): t = 2 from (t = 0, t = 1), then t = 3 from
//!   (t = 1, t̂ = 2) with the predicted action re-embedded. `states = 1` is the
//!   no-CoSMo ablation. `action_mode = text` is the action-as-text ablation:
//!   the first box as eight digit tokens instead of Φ_A.

pub mod blind;
pub mod decoder;

use candle_core::{Device, IndexOp, Module, Tensor};
use candle_nn::Embedding;
use serde::{Deserialize, Serialize};

use crate::model::clip::{ClipConfig, VisionEncoder};
use crate::error::{Error, Result};
use decoder::{TokenCache, TokenDecoder};
use crate::model::layers::{embedding, linear, Blocks, Linear, Vars};
use crate::model::tokenizer::TextTokenizer;
use crate::io::weights::WeightFile;

/// Hand boxes per state (human video has up to two hands).
pub const N_BOXES: usize = 2;
/// Robot state: end-effector xyz and gripper opening.
pub const STATE_DIM: usize = 4;
/// An action vector: boxes, their presence, robot state and a has-state flag.
pub const ACTION_DIM: usize = N_BOXES * 4 + N_BOXES + STATE_DIM + 1;
/// Digit tokens of a box in the text ablation (two per coordinate, 00..99).
pub const TEXT_DIGITS: usize = 8;

/// How an action enters the sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionMode {
    /// Φ_A embedding in the `<ACT>` slot, decoded by the action decoder.
    Embedding,
    /// The first box written as digit tokens (ablation).
    Text,
}

/// Stage I configuration; the same JSON schema as `train/model/stage1/__init__.py`'s `StageOneConfig`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageOneConfig {
    /// The frozen vision encoder's config (its weights are under `vision.`).
    pub clip: ClipConfig,
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
    /// Average-pooling factor of the patch grid.
    pub vision_pool: usize,
    /// Hidden width of the action encoder and decoder.
    pub action_hidden: usize,
    /// Decoded boxes are the last input box plus this times the decoder
    /// output (0: absolute boxes).
    pub anchor_step: f32,
    /// Input states: 2 (CoSMo) or 1 (ablation).
    pub states: usize,
    pub action_mode: ActionMode,
    pub max_prompt_tokens: usize,
    /// The prompt's `[PAD]`s are no position's keys (trained so), so the
    /// prefix pass leaves them out: the same result on fewer positions.
    #[serde(default)]
    pub mask_prompt_pad: bool,
    pub max_narration_tokens: usize,
    /// The action decoder reads the input states' actions (`[MASK]`ed ones
    /// as zeros) after the `<ACT>` state (the head round's `--with-actions`).
    #[serde(default)]
    pub act_dec_actions: bool,
    pub vocab_size: usize,
    /// Robot state normalization: (x - mean) / scale.
    pub state_mean: Vec<f32>,
    pub state_scale: Vec<f32>,
    pub pad_id: u32,
    pub bos_id: u32,
    pub eos_id: u32,
    pub mask_id: u32,
    pub act_id: u32,
    pub img_start_id: u32,
    pub img_end_id: u32,
    pub state_start_id: u32,
    pub state_end_id: u32,
    pub prompt_id: u32,
    pub narr_id: u32,
    /// Ids of the tokens '0'..'9'.
    pub digit_ids: Vec<u32>,
}

impl StageOneConfig {
    /// The action decoder's input: the `<ACT>` state, and with
    /// `act_dec_actions` the input states' actions.
    pub fn decoder_width(&self) -> usize {
        self.width + if self.act_dec_actions { self.states * ACTION_DIM } else { 0 }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(format!("stage1 config: {m}")));
        self.clip.validate()?;
        let sizes = [self.width, self.layers, self.heads, self.mlp_ratio, self.action_hidden, self.vocab_size];
        if sizes.iter().any(|&v| v == 0 || v > 1 << 16) {
            return bad(format!("sizes must be in 1..=65536: {sizes:?}"));
        }
        if self.width % self.heads != 0 {
            return bad(format!("width {} is not divisible by {} heads", self.width, self.heads));
        }
        let g = self.clip.image_size / self.clip.patch_size;
        if self.vision_pool == 0 || g % self.vision_pool != 0 {
            return bad(format!("vision_pool {} does not divide the {g}x{g} patch grid", self.vision_pool));
        }
        if !(1..=2).contains(&self.states) {
            return bad(format!("states must be 1 or 2, not {}", self.states));
        }
        if self.max_prompt_tokens == 0 || self.max_narration_tokens == 0 || self.max_prompt_tokens > 1024 {
            return bad("max_prompt_tokens and max_narration_tokens must be positive".into());
        }
        if self.state_mean.len() != STATE_DIM || self.state_scale.len() != STATE_DIM {
            return bad(format!("state_mean and state_scale need {STATE_DIM} values"));
        }
        if !(0.0..=1.0).contains(&self.anchor_step) {
            return bad(format!("anchor_step {} is not in [0, 1]", self.anchor_step));
        }
        if self.state_scale.iter().any(|&s| s == 0.0 || !s.is_finite()) {
            return bad("state_scale must be finite and non-zero".into());
        }
        if self.digit_ids.len() != 10 {
            return bad("digit_ids needs the ids of '0'..'9'".into());
        }
        if self.act_dec_actions && self.action_mode != ActionMode::Embedding {
            return bad("act_dec_actions needs action_mode \"embedding\" (the text mode has no decoder)".into());
        }
        let ids = [self.pad_id, self.bos_id, self.eos_id, self.mask_id, self.act_id, self.img_start_id,
            self.img_end_id, self.state_start_id, self.state_end_id, self.prompt_id, self.narr_id];
        if ids.iter().chain(&self.digit_ids).any(|&i| i as usize >= self.vocab_size) {
            return bad(format!("a special or digit id is outside the vocabulary of {}", self.vocab_size));
        }
        Ok(())
    }

    /// Vision tokens per state.
    pub fn vision_tokens(&self) -> usize {
        let g = self.clip.image_size / self.clip.patch_size / self.vision_pool;
        1 + g * g
    }

    /// Positions an action takes in a state (`<ACT>`, plus digits in text mode).
    pub fn action_slots(&self) -> usize {
        match self.action_mode {
            ActionMode::Embedding => 1,
            ActionMode::Text => 1 + TEXT_DIGITS,
        }
    }

    pub fn state_len(&self) -> usize {
        4 + self.vision_tokens() + self.action_slots()
    }

    /// Position of `<NARR>`.
    pub fn narr_start(&self) -> usize {
        1 + self.states * self.state_len() + 1 + self.max_prompt_tokens
    }

    pub fn max_seq(&self) -> usize {
        let digits = if self.action_mode == ActionMode::Text { TEXT_DIGITS } else { 0 };
        self.narr_start() + 1 + self.max_narration_tokens + 1 + digits
    }

    /// First vision position of state `s`.
    pub fn vision_slot(&self, s: usize) -> usize {
        1 + s * self.state_len() + 2
    }

    /// Position of the `<ACT>` of state `s`.
    pub fn action_slot(&self, s: usize) -> usize {
        self.vision_slot(s) + self.vision_tokens() + 1
    }
}

/// Three linear layers with SiLU between them (`fc1`, `fc2`, `fc3`).
#[derive(Debug, Clone)]
pub struct Mlp3 {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
}

impl Mlp3 {
    pub fn new(d_in: usize, hidden: usize, d_out: usize, vb: &Vars) -> candle_core::Result<Self> {
        Ok(Mlp3 {
            fc1: linear(d_in, hidden, &vb.pp("fc1"))?,
            fc2: linear(hidden, hidden, &vb.pp("fc2"))?,
            fc3: linear(hidden, d_out, &vb.pp("fc3"))?,
        })
    }
}

impl Module for Mlp3 {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.fc3.forward(&self.fc2.forward(&self.fc1.forward(x)?.silu()?)?.silu()?)
    }
}

/// (b, 1 + g², c) CLIP tokens -> (b, K, c): the class token, then the patch
/// grid average-pooled by `vision_pool` (row-major).
pub fn pool_tokens(tokens: &Tensor, cfg: &StageOneConfig) -> candle_core::Result<Tensor> {
    pool_grid(tokens, cfg.clip.image_size / cfg.clip.patch_size, cfg.vision_pool)
}

/// [`pool_tokens`] of a `g` x `g` patch grid by `p` (Stage II's conditioner
/// pools the same Φ_V tokens by its own factor).
pub fn pool_grid(tokens: &Tensor, g: usize, p: usize) -> candle_core::Result<Tensor> {
    let (b, n, c) = tokens.dims3()?;
    if p == 0 || g % p != 0 || n != 1 + g * g {
        candle_core::bail!("cannot pool {n} tokens of a {g}x{g} grid by {p}");
    }
    let grid = tokens
        .narrow(1, 1, g * g)?
        .reshape((b, g / p, p, g / p, p, c))?
        .mean(4)?
        .mean(2)?
        .reshape((b, (g / p) * (g / p), c))?;
    Tensor::cat(&[&tokens.narrow(1, 0, 1)?, &grid], 1)
}

/// Features (K', c) of a pooling at least as fine as `cfg`'s -> (K, c), or
/// `None` where K' is no such pooling (averages of equal blocks of averages:
/// the same as pooling the patch grid by `vision_pool` directly).
fn repool(f: &Tensor, cfg: &StageOneConfig) -> Option<candle_core::Result<Tensor>> {
    let (n, _) = f.dims2().ok()?;
    if n == cfg.vision_tokens() {
        return Some(Ok(f.clone()));
    }
    let g = cfg.clip.image_size / cfg.clip.patch_size / cfg.vision_pool;
    let gf = (1..=cfg.clip.image_size).find(|&x| 1 + x * x >= n)?;
    if 1 + gf * gf != n || gf % g != 0 {
        return None;
    }
    Some(f.unsqueeze(0).and_then(|t| pool_grid(&t, gf, gf / g)).and_then(|t| t.squeeze(0)))
}

/// A hand action: up to [`N_BOXES`] boxes (normalized xyxy) and, for robot
/// data, the end-effector xyz and gripper opening.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Action {
    pub boxes: Vec<[f32; 4]>,
    pub robot_state: Option<[f32; 4]>,
}

impl Action {
    /// Checks boxes: finite, in [0, 1], x0 <= x1 and y0 <= y1, at most two.
    pub fn validate(&self) -> Result<()> {
        if self.boxes.len() > N_BOXES {
            return Err(Error::Invalid(format!("{} boxes given for one frame; at most {N_BOXES}", self.boxes.len())));
        }
        for b in &self.boxes {
            if b.iter().any(|v| !v.is_finite() || !(0.0..=1.0).contains(v)) {
                return Err(Error::Invalid(format!("box {b:?} is not normalized xyxy in [0, 1]")));
            }
            if b[0] > b[2] || b[1] > b[3] {
                return Err(Error::Invalid(format!("box {b:?} has x0 > x1 or y0 > y1; boxes are x0,y0,x1,y1")));
            }
        }
        if let Some(s) = &self.robot_state {
            if s.iter().any(|v| !v.is_finite()) {
                return Err(Error::Invalid(format!("robot state {s:?} is not finite")));
            }
        }
        Ok(())
    }

    /// The action vector Φ_A reads (mirror of `action_vector`).
    pub fn vector(&self, cfg: &StageOneConfig) -> [f32; ACTION_DIM] {
        let mut v = [0f32; ACTION_DIM];
        for (i, b) in self.boxes.iter().take(N_BOXES).enumerate() {
            v[4 * i..4 * i + 4].copy_from_slice(b);
            v[4 * N_BOXES + i] = 1.0;
        }
        if let Some(s) = &self.robot_state {
            for k in 0..STATE_DIM {
                v[5 * N_BOXES + k] = (s[k] - cfg.state_mean[k]) / cfg.state_scale[k];
            }
            v[ACTION_DIM - 1] = 1.0;
        }
        v
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Decoder output (ACTION_DIM - 1 values) -> the action vector fed back for
/// the next step (mirror of `decode_action`). A box slot the last input
/// state has (`anchor`: its action vector, `None` when `[MASK]`ed) is that box
/// plus `anchor_step` x the output, corners re-ordered (the decoder predicts
/// the motion); other slots are absolute (sigmoid centre and size).
pub fn decode_action(raw: &[f32; ACTION_DIM - 1], anchor: Option<&[f32; ACTION_DIM]>, anchor_step: f32) -> [f32; ACTION_DIM] {
    let mut v = [0f32; ACTION_DIM];
    for i in 0..N_BOXES {
        let r = &raw[4 * i..4 * i + 4];
        let b = match anchor {
            Some(a) if anchor_step > 0.0 && a[4 * N_BOXES + i] > 0.5 => {
                let q: Vec<f32> = (0..4).map(|k| (a[4 * i + k] + anchor_step * r[k]).clamp(0.0, 1.0)).collect();
                [q[0].min(q[2]), q[1].min(q[3]), q[0].max(q[2]), q[1].max(q[3])]
            }
            _ => {
                let s: Vec<f32> = r.iter().map(|&x| sigmoid(x)).collect();
                let (cx, cy, w, h) = (s[0], s[1], s[2], s[3]);
                [cx - w * 0.5, cy - h * 0.5, cx + w * 0.5, cy + h * 0.5].map(|x| x.clamp(0.0, 1.0))
            }
        };
        v[4 * i..4 * i + 4].copy_from_slice(&b);
        v[4 * N_BOXES + i] = sigmoid(raw[4 * N_BOXES + i]);
    }
    v[5 * N_BOXES..5 * N_BOXES + STATE_DIM].copy_from_slice(&raw[5 * N_BOXES..5 * N_BOXES + STATE_DIM]);
    v[ACTION_DIM - 1] = 1.0;
    v
}

/// Box (xyxy) -> eight digits, two per coordinate (mirror of `box_digits`).
pub fn box_digits(b: &[f32; 4]) -> [u32; TEXT_DIGITS] {
    let mut d = [0u32; TEXT_DIGITS];
    for k in 0..4 {
        let q = (b[k].clamp(0.0, 1.0) * 99.0).round_ties_even() as u32;
        d[2 * k] = q / 10;
        d[2 * k + 1] = q % 10;
    }
    d
}

/// Eight digits -> box (mirror of `digits_box`).
pub fn digits_box(d: &[u32; TEXT_DIGITS]) -> [f32; 4] {
    let v: Vec<f32> = (0..4).map(|k| (d[2 * k] * 10 + d[2 * k + 1]) as f32 / 99.0).collect();
    [v[0].min(v[2]), v[1].min(v[3]), v[0].max(v[2]), v[1].max(v[3])]
}

/// One input state of a step.
#[derive(Debug, Clone)]
pub struct StateInput {
    /// Pooled Φ_V features (K, vision_width), or `None` for a `[MASK]` frame.
    /// A finer pooling (Stage II's, more tokens) is pooled to this model's.
    pub features: Option<Tensor>,
    /// The action vector, or `None` for a `[MASK]` action.
    pub action: Option<[f32; ACTION_DIM]>,
    /// The action as digits (text mode).
    pub digits: Option<[u32; TEXT_DIGITS]>,
}

/// How the next token is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    /// The most likely token (the evaluation setting).
    Greedy,
    /// A draw from softmax(logits / temperature) with a seeded generator.
    Seeded { seed: u64, temperature: f32 },
}

/// The output of one rollout step.
#[derive(Debug, Clone)]
pub struct StepOutput {
    pub narration_ids: Vec<u32>,
    /// The predicted action vector (decoded; in text mode built from the digits).
    pub action: [f32; ACTION_DIM],
    pub digits: Option<[u32; TEXT_DIGITS]>,
    /// Hidden state at the generated `<ACT>` (width).
    pub action_embedding: Vec<f32>,
    /// Hidden states at the narration positions (n, width).
    pub text_embedding: Vec<Vec<f32>>,
}

/// One predicted state.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StatePrediction {
    /// Predicted hand boxes (normalized xyxy): the first slot (the primary
    /// hand) always, a second where its presence is > 0.5.
    pub boxes: Vec<[f32; 4]>,
    /// Presence probability of each box slot.
    pub box_presence: Vec<f32>,
    /// Predicted end-effector xyz and gripper (robot data).
    pub robot_state: [f32; 4],
    pub narration: String,
    #[serde(skip)]
    pub narration_ids: Vec<u32>,
    /// Stage II's action condition: hidden state at the predicted `<ACT>`.
    #[serde(skip)]
    pub action_embedding: Vec<f32>,
    /// Stage II's T_A condition: hidden states of the narration tokens.
    #[serde(skip)]
    pub text_embedding: Vec<Vec<f32>>,
}

/// Predictions for t = 2 and t = 3.
#[derive(Debug, Clone, Serialize)]
pub struct Prediction {
    pub states: Vec<StatePrediction>,
    /// The prompt was longer than the model reads and was cut.
    pub prompt_truncated: bool,
}

/// Stage I: Φ_V, F, the autoregressive model, Φ_A and the action decoder.
#[derive(Debug, Clone)]
pub struct StageOne {
    pub vision: VisionEncoder,
    proj: Linear,
    token_embed: Embedding,
    pos_embed: Tensor,
    blocks: Blocks,
    act_enc: Option<Mlp3>,
    act_dec: Option<Mlp3>,
    /// The blocks, `ln_final` and `lm_head` for token-at-a-time generation.
    decoder: TokenDecoder,
    /// `token_embed` and `pos_embed` as rows (vocab, width) and (max_seq, width).
    rows: (Vec<f32>, Vec<f32>),
    pub cfg: StageOneConfig,
}

fn choose(logits: &[f32], allowed: Option<&[u32]>, sampling: Sampling, rng: &mut crate::rng::SplitMix64) -> u32 {
    let cand: Vec<(u32, f32)> = match allowed {
        Some(ids) => ids.iter().map(|&i| (i, logits[i as usize])).collect(),
        None => logits.iter().enumerate().map(|(i, &l)| (i as u32, l)).collect(),
    };
    // first maximum, as torch.argmax
    let best = cand.iter().fold(cand[0], |b, &c| if c.1 > b.1 { c } else { b });
    match sampling {
        Sampling::Greedy => best.0,
        Sampling::Seeded { temperature, .. } if temperature <= 0.0 => best.0,
        Sampling::Seeded { temperature, .. } => {
            let w: Vec<f32> = cand.iter().map(|c| ((c.1 - best.1) / temperature).exp()).collect();
            let total: f32 = w.iter().sum();
            let mut u = rng.next_f32() * total;
            for (c, wi) in cand.iter().zip(&w) {
                if u < *wi {
                    return c.0;
                }
                u -= wi;
            }
            best.0
        }
    }
}

impl StageOne {
    /// Weight-file kind written by `train/model/stage1/train.py`.
    pub const KIND: &'static str = "stage1";

    pub fn new(cfg: &StageOneConfig, vb: &Vars) -> Result<Self> {
        cfg.validate()?;
        let w = cfg.width;
        let (act_enc, act_dec) = match cfg.action_mode {
            ActionMode::Embedding => (
                Some(Mlp3::new(ACTION_DIM, cfg.action_hidden, w, &vb.pp("act_enc"))?),
                Some(Mlp3::new(cfg.decoder_width(), cfg.action_hidden, ACTION_DIM - 1, &vb.pp("act_dec"))?),
            ),
            ActionMode::Text => (None, None),
        };
        let token_embed = embedding(cfg.vocab_size, w, &vb.pp("token_embed"))?;
        let pos_embed = vb.get((cfg.max_seq(), w), "pos_embed")?;
        let blocks = Blocks::new(cfg.layers, w, cfg.heads, cfg.mlp_ratio, vb)?;
        let decoder = TokenDecoder::new(blocks.clone(), w, cfg.vocab_size, vb)?;
        let rows = (
            token_embed.embeddings().flatten_all()?.to_vec1::<f32>()?,
            pos_embed.flatten_all()?.to_vec1::<f32>()?,
        );
        Ok(StageOne {
            vision: VisionEncoder::new(&cfg.clip, &vb.pp("vision"))?,
            proj: linear(cfg.clip.vision_width, w, &vb.pp("proj"))?,
            token_embed,
            pos_embed,
            blocks,
            act_enc,
            act_dec,
            decoder,
            rows,
            cfg: cfg.clone(),
        })
    }

    /// Loads a Stage I weight file from its bytes (config and checksum checked).
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        Self::from_weights(&WeightFile::parse(bytes, name, Self::KIND)?, name)
    }

    /// From a parsed (checked) weight file.
    pub fn from_weights(wf: &WeightFile, name: &str) -> Result<Self> {
        let cfg: StageOneConfig = wf.config(name)?;
        StageOne::new(&cfg, &wf.vars()?)
    }

    /// Checks that `tok` is the tokenizer these weights were trained with.
    pub fn check_tokenizer(&self, tok: &TextTokenizer) -> Result<()> {
        let (c, s) = (&self.cfg, tok.special());
        let ours = [c.pad_id, c.bos_id, c.eos_id, c.mask_id, c.act_id, c.img_start_id, c.img_end_id,
            c.state_start_id, c.state_end_id, c.prompt_id, c.narr_id];
        let theirs = [s.pad, s.bos, s.eos, s.mask, s.act, s.img_start, s.img_end, s.state_start, s.state_end,
            s.prompt, s.narr];
        let digits: Vec<u32> = (0..10).filter_map(|d| tok.token_id(&d.to_string())).collect();
        if tok.vocab_size() != c.vocab_size || ours != theirs || digits != c.digit_ids {
            return Err(Error::Invalid(format!(
                "the tokenizer ({} ids) is not the one this Stage I model was trained with ({} ids); \
                 use the tokenizer.json shipped with the weights",
                tok.vocab_size(), c.vocab_size
            )));
        }
        Ok(())
    }

    /// Pooled Φ_V features of frames.
    ///
    /// # Shapes
    /// `images`: (b, 3, S, S) in [0, 1] -> (b, K, vision_width).
    pub fn features(&self, images: &Tensor) -> Result<Tensor> {
        Ok(pool_tokens(&self.vision.tokens(images)?, &self.cfg)?)
    }

    /// Φ_V features pooled by `pool` instead of this model's factor (Stage
    /// II's conditioner reads them at its own; a finer pooling is also this
    /// model's input, pooled again, see [`StateInput::features`]).
    pub fn features_at(&self, images: &Tensor, pool: usize) -> Result<Tensor> {
        let g = self.cfg.clip.image_size / self.cfg.clip.patch_size;
        if pool == 0 || g % pool != 0 {
            return Err(Error::Invalid(format!("a pooling by {pool} of the {g}x{g} patch grid")));
        }
        Ok(pool_grid(&self.vision.tokens(images)?, g, pool)?)
    }

    /// Φ_A of an action vector -> (width).
    fn embed_action(&self, a: &[f32; ACTION_DIM]) -> Result<Tensor> {
        let enc = self.act_enc.as_ref().ok_or_else(|| Error::Invalid("this model has no action encoder".into()))?;
        let x = Tensor::from_slice(a, (1, ACTION_DIM), &Device::Cpu)?;
        Ok(enc.forward(&x)?.squeeze(0)?)
    }

    /// The action decoder's raw output (what [`decode_action`] reads) at the
    /// `<ACT>` state `h_act` (width), after the input `states`; with
    /// `act_dec_actions` it reads their actions too (a `[MASK]`ed one as zeros).
    pub fn decode_raw(&self, h_act: &[f32], states: &[StateInput]) -> Result<[f32; ACTION_DIM - 1]> {
        let c = &self.cfg;
        let dec = self.act_dec.as_ref().ok_or_else(|| Error::Invalid("this model has no action decoder".into()))?;
        if h_act.len() != c.width || states.len() != c.states {
            return Err(Error::Invalid(format!(
                "the action decoder reads a state of {} and {} input states, given {} and {}",
                c.width,
                c.states,
                h_act.len(),
                states.len()
            )));
        }
        let mut x = h_act.to_vec();
        if c.act_dec_actions {
            x.extend(states.iter().flat_map(|s| s.action.unwrap_or([0.0; ACTION_DIM])));
        }
        dec.forward(&Tensor::from_slice(&x, (1, x.len()), &Device::Cpu)?)?
            .squeeze(0)?
            .to_vec1::<f32>()?
            .try_into()
            .map_err(|_| Error::Invalid("the action decoder's output has the wrong size".into()))
    }

    /// What stands at a state's `<ACT>` slot: `<ACT>` + Φ_A(a), or the
    /// `[MASK]` embedding for `None` (mirror of `slot_embedding`): Stage II's
    /// action embedding of a time step.
    ///
    /// # Shapes
    /// -> (width).
    pub fn slot_embedding(&self, action: Option<&[f32; ACTION_DIM]>) -> Result<Tensor> {
        let id = if action.is_some() { self.cfg.act_id } else { self.cfg.mask_id };
        let e = self.token_embed.forward(&Tensor::new(&[id], &Device::Cpu)?)?.squeeze(0)?;
        Ok(match action {
            Some(a) => (e + self.embed_action(a)?)?,
            None => e,
        })
    }

    /// Prefix ids up to and including `<NARR>` (mirror of `prefix_ids`).
    pub fn prefix_ids(&self, states: &[StateInput], prompt: &[u32]) -> Result<Vec<u32>> {
        let c = &self.cfg;
        if states.len() != c.states {
            return Err(Error::Invalid(format!("{} states given, the model reads {}", states.len(), c.states)));
        }
        let mut ids = vec![c.pad_id; c.narr_start() + 1];
        ids[0] = c.bos_id;
        for (s, st) in states.iter().enumerate() {
            let p = 1 + s * c.state_len();
            ids[p] = c.state_start_id;
            ids[p + 1] = c.img_start_id;
            ids[c.vision_slot(s) + c.vision_tokens()] = c.img_end_id;
            let a0 = c.action_slot(s);
            ids[a0] = c.act_id;
            if c.action_mode == ActionMode::Text {
                for k in 0..TEXT_DIGITS {
                    ids[a0 + 1 + k] = match (&st.digits, &st.action) {
                        (Some(d), Some(_)) => *c.digit_ids.get(d[k] as usize).ok_or_else(|| {
                            Error::Invalid(format!("state {s}: digit {} is not 0..9", d[k]))
                        })?,
                        _ => c.mask_id,
                    };
                }
            }
            ids[p + c.state_len() - 1] = c.state_end_id;
        }
        let p0 = 1 + c.states * c.state_len();
        ids[p0] = c.prompt_id;
        for (k, &t) in prompt.iter().take(c.max_prompt_tokens).enumerate() {
            ids[p0 + 1 + k] = t;
        }
        ids[c.narr_start()] = c.narr_id;
        Ok(ids)
    }

    /// Input embeddings of the prefix (1, L', width), positions added, and
    /// its length L (`narr_start + 1`): with `mask_prompt_pad` the rows of the
    /// prompt's `[PAD]`s are left out (L' < L), which no position attends to.
    fn embed_prefix(&self, states: &[StateInput], prompt: &[u32]) -> Result<(Tensor, usize)> {
        let c = &self.cfg;
        let ids = self.prefix_ids(states, prompt)?;
        let kept: Option<Vec<u32>> = c.mask_prompt_pad.then(|| {
            let p0 = 1 + c.states * c.state_len();
            (0..ids.len() as u32).filter(|&i| !(i as usize > p0 && (i as usize) < c.narr_start() && ids[i as usize] == c.pad_id)).collect()
        });
        let n = ids.len();
        let x = self.token_embed.forward(&Tensor::new(ids, &Device::Cpu)?)?; // (L, w)
        let mask_e = self.token_embed.forward(&Tensor::new(&[c.mask_id], &Device::Cpu)?)?; // (1, w)
        let k = c.vision_tokens();
        let mut parts = Vec::new();
        let mut pos = 0;
        for (s, st) in states.iter().enumerate() {
            let v0 = c.vision_slot(s);
            parts.push(x.narrow(0, pos, v0 - pos)?);
            parts.push(match &st.features {
                Some(f) => {
                    let (fk, fc) = f.dims2()?;
                    let f = match repool(f, c) {
                        Some(f) if fc == c.clip.vision_width => f?,
                        _ => return Err(Error::Invalid(format!("state {s}: features {fk}x{fc}, expected {k}x{} (or a finer pooling)", c.clip.vision_width))),
                    };
                    self.proj.forward(&f)?
                }
                None => mask_e.repeat((k, 1))?,
            });
            if c.action_mode == ActionMode::Embedding {
                let a0 = c.action_slot(s);
                parts.push(x.narrow(0, v0 + k, a0 - v0 - k)?);
                parts.push(match &st.action {
                    Some(a) => (x.i(a0)? + self.embed_action(a)?)?.unsqueeze(0)?,
                    None => mask_e.clone(),
                });
                pos = a0 + 1;
            } else {
                pos = v0 + k;
            }
        }
        parts.push(x.narrow(0, pos, n - pos)?);
        let x = (Tensor::cat(&parts, 0)? + self.pos_embed.narrow(0, 0, n)?)?;
        let x = match kept {
            Some(rows) if rows.len() < n => x.index_select(&Tensor::new(rows, &Device::Cpu)?, 0)?,
            _ => x,
        };
        Ok((x.unsqueeze(0)?, n))
    }

    /// Hidden states and logits of a whole sequence at once (no cache), for
    /// tests against the PyTorch forward: `ids` is the full row (prefix +
    /// tail), `states` fill the vision and action slots.
    ///
    /// # Shapes
    /// -> (logits (L, vocab), hidden (L, width)), without the rows of the
    /// prompt's `[PAD]`s where `mask_prompt_pad` leaves them out.
    pub fn forward_full(&self, states: &[StateInput], prompt: &[u32], tail: &[u32]) -> Result<(Tensor, Tensor)> {
        let (pre, n) = self.embed_prefix(states, prompt)?;
        if n + tail.len() > self.cfg.max_seq() {
            return Err(Error::Invalid(format!("sequence of {} is longer than {}", n + tail.len(), self.cfg.max_seq())));
        }
        let x = if tail.is_empty() {
            pre
        } else {
            let t = self.token_embed.forward(&Tensor::new(tail, &Device::Cpu)?)?;
            let t = (t + self.pos_embed.narrow(0, n, tail.len())?)?.unsqueeze(0)?;
            Tensor::cat(&[&pre, &t], 1)?
        };
        let rows = x.dim(1)?;
        let h = self.decoder.norm(&self.blocks.forward(&x, true)?.flatten_all()?.to_vec1::<f32>()?);
        let logits = self.decoder.logits(&h)?;
        let v = self.decoder.vocab();
        Ok((Tensor::from_vec(logits, (rows, v), &Device::Cpu)?, Tensor::from_vec(h, (rows, self.cfg.width), &Device::Cpu)?))
    }

    /// The prefix through the blocks (all positions at once, then a token at a time: `crate::model::stage1::decoder`): the
    /// token cache for generation and the last position's hidden state.
    fn start(&self, states: &[StateInput], prompt: &[u32]) -> Result<(TokenCache, usize, Vec<f32>)> {
        let (x, pos) = self.embed_prefix(states, prompt)?;
        let (cache, h) = self.decoder.start(x.flatten_all()?.to_vec1::<f32>()?)?;
        Ok((cache, pos, h))
    }

    /// The narration's token decoder (the blocks against a key/value cache, the LM head).
    pub fn token_decoder(&self) -> &TokenDecoder {
        &self.decoder
    }

    /// Feeds one token at position `pos` after the cached ones -> hidden (width).
    fn feed(&self, id: u32, pos: usize, cache: &mut TokenCache) -> Result<Vec<f32>> {
        let w = self.cfg.width;
        let (tok, p) = (&self.rows.0, &self.rows.1);
        if id as usize >= self.cfg.vocab_size || pos >= self.cfg.max_seq() {
            return Err(Error::Invalid(format!("token {id} at position {pos}: past the vocabulary or the sequence")));
        }
        let x: Vec<f32> = tok[id as usize * w..][..w].iter().zip(&p[pos * w..][..w]).map(|(a, b)| a + b).collect();
        Ok(self.decoder.feed(&x, cache)?)
    }

    fn logits(&self, h: &[f32]) -> Result<Vec<f32>> {
        Ok(self.decoder.logits(h)?)
    }

    /// Hidden states and logits of `tail` fed a token at a time after the
    /// prefix, as generation runs them (the token decoder); the same as
    /// [`StageOne::forward_full`]'s last rows, which the tests check.
    ///
    /// # Shapes
    /// -> (logits (tail, vocab), hidden (tail, width)), as rows.
    pub fn forward_tokens(&self, states: &[StateInput], prompt: &[u32], tail: &[u32]) -> Result<(Vec<Vec<f32>>, Vec<Vec<f32>>)> {
        let (mut cache, mut pos, _) = self.start(states, prompt)?;
        let (mut logits, mut hidden) = (Vec::new(), Vec::new());
        for &id in tail {
            let h = self.feed(id, pos, &mut cache)?;
            pos += 1;
            logits.push(self.logits(&h)?);
            hidden.push(h);
        }
        Ok((logits, hidden))
    }

    /// One rollout step: generates the narration of the next action, then
    /// `<ACT>`, and decodes the next state's action (mirror of `generate`).
    pub fn step(&self, states: &[StateInput], prompt: &[u32], sampling: Sampling) -> Result<StepOutput> {
        let c = &self.cfg;
        let (mut caches, mut pos, mut h_last) = self.start(states, prompt)?;
        let seed = match sampling {
            Sampling::Seeded { seed, .. } => seed,
            Sampling::Greedy => 0,
        };
        let mut rng = crate::rng::SplitMix64::new(seed);
        let mut narration_ids = Vec::new();
        let mut text_embedding = Vec::new();
        loop {
            let next = if narration_ids.len() == c.max_narration_tokens {
                c.act_id
            } else {
                choose(&self.logits(&h_last)?, None, sampling, &mut rng)
            };
            h_last = self.feed(next, pos, &mut caches)?;
            pos += 1;
            if next == c.act_id {
                break;
            }
            narration_ids.push(next);
            text_embedding.push(h_last.clone());
        }
        let action_embedding = h_last.clone();
        let (action, digits) = match c.action_mode {
            ActionMode::Embedding => {
                let anchor = states.last().and_then(|s| s.action.as_ref());
                (decode_action(&self.decode_raw(&h_last, states)?, anchor, c.anchor_step), None)
            }
            ActionMode::Text => {
                let mut d = [0u32; TEXT_DIGITS];
                for k in 0..TEXT_DIGITS {
                    let id = choose(&self.logits(&h_last)?, Some(&c.digit_ids), Sampling::Greedy, &mut rng);
                    d[k] = c.digit_ids.iter().position(|&x| x == id).unwrap_or(0) as u32;
                    if k + 1 < TEXT_DIGITS {
                        h_last = self.feed(id, pos, &mut caches)?;
                        pos += 1;
                    }
                }
                let a = Action { boxes: vec![digits_box(&d)], robot_state: None };
                (a.vector(c), Some(d))
            }
        };
        Ok(StepOutput { narration_ids, action, digits, action_embedding, text_embedding })
    }

    /// Readable form of a step's output.
    pub fn state_prediction(&self, tok: &TextTokenizer, o: StepOutput) -> Result<StatePrediction> {
        let c = &self.cfg;
        let a = &o.action;
        let presence: Vec<f32> = (0..N_BOXES).map(|i| a[4 * N_BOXES + i]).collect();
        // the first slot (the primary hand, the one evaluated) always, the others where present
        let boxes: Vec<[f32; 4]> = (0..N_BOXES)
            .filter(|&i| i == 0 || presence[i] > 0.5)
            .map(|i| [a[4 * i], a[4 * i + 1], a[4 * i + 2], a[4 * i + 3]])
            .collect();
        let mut robot_state = [0f32; 4];
        for k in 0..STATE_DIM {
            robot_state[k] = a[5 * N_BOXES + k] * c.state_scale[k] + c.state_mean[k];
        }
        Ok(StatePrediction {
            boxes,
            box_presence: presence,
            robot_state,
            narration: tok.decode(&o.narration_ids)?,
            narration_ids: o.narration_ids,
            action_embedding: o.action_embedding,
            text_embedding: o.text_embedding,
        })
    }
}

/// The first box of an action vector.
pub fn first_box(a: &[f32; ACTION_DIM]) -> [f32; 4] {
    [a[0], a[1], a[2], a[3]]
}
