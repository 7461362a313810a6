//! Stage II: action-enhanced frame prediction (paper, Method, "Frame
//! Prediction"). The condition fusion ([`fusion`], with the block-wise
//! causal cross-attention of [`cca`]) turns Stage I's outputs, the frames'
//! features and the prompt into C; the latent diffusion UNet ([`unet`])
//! denoises the next frame's VAE latent ([`vae`]) under C. Mirror:
//! `train/model/stage2/`. The denoising loop is [`crate::pipeline`]'s.

pub mod cca;
pub mod fusion;
pub mod unet;
pub mod vae;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::model::layers::Vars;
use crate::model::stage1::{StageOne, StepOutput, ACTION_DIM};
pub use fusion::{ConditionConfig, Conditioner};

/// The whole Stage II model's configuration; the same JSON schema as
/// `train/model/stage2/__init__.py`'s `StageTwoConfig`. `clip` configures ψ.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageTwoConfig {
    pub clip: crate::model::clip::ClipConfig,
    pub vae: vae::VaeConfig,
    pub unet: unet::UnetConfig,
    pub cond: ConditionConfig,
    pub scheduler: crate::diffusion::scheduler::SchedulerConfig,
    /// Default denoising steps.
    pub steps: usize,
    /// Image-to-image strength: the fraction of the schedule run from the noised z_n.
    pub strength: f64,
    /// Classifier-free guidance scale of the action condition (1: none).
    #[serde(default = "one")]
    pub guidance_action: f64,
    /// Classifier-free guidance scale of the text condition (1: none).
    #[serde(default = "one")]
    pub guidance_text: f64,
}

fn one() -> f64 {
    1.0
}

/// Which conditions are replaced by their null (classifier-free
/// guidance): the text (ψ(T) and the narration's T_A zeros, T_A one position
/// long) or the action (the action embeddings and both box maps zeros), as
/// `train/model/stage2/data.py`'s `null_conditions` drops them in training.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Null {
    pub text: bool,
    pub action: bool,
}

/// C and the box maps of one condition set: the full one, or a null one
/// with its guidance scale.
#[derive(Debug, Clone)]
pub struct Conditions {
    pub cond: Tensor,
    pub maps: Option<Tensor>,
    /// (scale, C, maps) of each guided condition with that condition nulled.
    pub guide: Vec<(f64, Tensor, Option<Tensor>)>,
}

/// ψ, the conditioner, the VAE and the UNet.
#[derive(Debug, Clone)]
pub struct StageTwo {
    pub text: crate::model::clip::TextEncoder,
    pub cond: Conditioner,
    pub vae: vae::Vae,
    pub unet: unet::Unet,
    pub cfg: StageTwoConfig,
}

impl StageTwo {
    pub const KIND: &'static str = "stage2";

    pub fn new(cfg: &StageTwoConfig, vb: &Vars) -> Result<Self> {
        cfg.clip.validate()?;
        if cfg.unet.cond_width != cfg.cond.width || cfg.unet.latent_channels != cfg.vae.latent_channels {
            return Err(Error::Invalid("stage2 config: the UNet's cond_width/latent_channels must match the conditioner's width and the VAE's".into()));
        }
        Ok(StageTwo {
            text: crate::model::clip::TextEncoder::new(&cfg.clip, &vb.pp("text"))?,
            cond: Conditioner::new(&cfg.cond, &vb.pp("cond"))?,
            vae: vae::Vae::new(&cfg.vae, &vb.pp("vae"))?,
            unet: unet::Unet::new(&cfg.unet, &vb.pp("unet"))?,
            cfg: cfg.clone(),
        })
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        Self::from_weights(&crate::io::weights::WeightFile::parse(bytes, name, Self::KIND)?, name)
    }

    /// From a parsed (checked) weight file.
    pub fn from_weights(wf: &crate::io::weights::WeightFile, name: &str) -> Result<Self> {
        let cfg: StageTwoConfig = wf.config(name)?;
        StageTwo::new(&cfg, &wf.vars()?)
    }

    /// The UNet's box maps (1, 2, s, s) from the last and the next action
    /// vectors (`None`: unknown), or `None` if it takes none.
    pub fn box_maps(&self, last: Option<&[f32]>, next: &[f32]) -> Result<Option<Tensor>> {
        if self.unet.cfg.box_maps == 0 {
            return Ok(None);
        }
        let s = self.cfg.vae.latent_size();
        let n = crate::model::stage1::N_BOXES;
        let mut v = unet::box_map(last, s, n);
        v.extend(unet::box_map(Some(next), s, n));
        Ok(Some(Tensor::from_vec(v, (1, 2, s, s), &Device::Cpu)?))
    }

    /// Stage II's conditions of the frame after Stage I's step `out`: C
    /// from the two input states' Φ_V features (a `[MASK]` frame as `zeros`),
    /// ψ(T) `psi`, the narration's hidden states and the action embeddings of
    /// t = 0..2 (Stage I's `<ACT>` slots); and the UNet's box maps of the last
    /// and the predicted action; with `null`, those conditions nulled.
    #[allow(clippy::too_many_arguments)]
    pub fn conditions(&self, s1: &StageOne, feats: &[Option<Tensor>; 2], zeros: &Tensor, psi: &Tensor,
                      acts: &[Option<[f32; ACTION_DIM]>; 2], out: &StepOutput, null: Null) -> Result<(Tensor, Option<Tensor>)> {
        let mut slots = Vec::new();
        for a in acts {
            slots.push(s1.slot_embedding(a.as_ref())?);
        }
        slots.push(s1.slot_embedding(Some(&out.action))?);
        let mut slots = Tensor::stack(&slots, 0)?;
        let width = s1.cfg.width;
        let (psi, ta) = if null.text {
            (psi.zeros_like()?, Tensor::zeros((1, width), candle_core::DType::F32, &Device::Cpu)?)
        } else {
            let mut ta: Vec<f32> = out.text_embedding.iter().flatten().copied().collect();
            ta.extend(&out.action_embedding);
            (psi.clone(), Tensor::from_vec(ta, (out.text_embedding.len() + 1, width), &Device::Cpu)?)
        };
        let vis = Tensor::stack(&[feats[0].clone().unwrap_or(zeros.clone()), feats[1].clone().unwrap_or(zeros.clone())], 0)?;
        let mut maps = self.box_maps(acts[1].as_ref().map(|a| a.as_slice()), &out.action)?;
        if null.action {
            slots = slots.zeros_like()?;
            maps = maps.map(|m| m.zeros_like()).transpose()?;
        }
        let cond = self.cond.forward(&vis, &psi, &ta, &slots)?;
        Ok((cond, maps))
    }

    /// [`StageTwo::conditions`] with, for each condition whose guidance
    /// scale in `scales` = (action, text) is not 1, the set with it nulled.
    #[allow(clippy::too_many_arguments)]
    pub fn guided_conditions(&self, s1: &StageOne, feats: &[Option<Tensor>; 2], zeros: &Tensor, psi: &Tensor,
                             acts: &[Option<[f32; ACTION_DIM]>; 2], out: &StepOutput, scales: [f64; 2]) -> Result<Conditions> {
        let (cond, maps) = self.conditions(s1, feats, zeros, psi, acts, out, Null::default())?;
        let mut guide = Vec::new();
        for (scale, null) in [(scales[0], Null { action: true, text: false }), (scales[1], Null { text: true, action: false })] {
            if scale != 1.0 {
                let (c, m) = self.conditions(s1, feats, zeros, psi, acts, out, null)?;
                guide.push((scale, c, m));
            }
        }
        Ok(Conditions { cond, maps, guide })
    }
}
