//! Stage II's condition fusion (paper, Method, "Action-Enhanced Frame
//! Prediction"): C = [C_V, C_T, C_A] for the UNet's cross-attention.
//! Mirror: `train/model/stage2/fusion.py` (whose doc comment gives our
//! reading of the paper's CCA in full).
//!
//! - C_V = CCA(SelfAttn(F(Φ_V(V_0..n)))): queries are the Stage I action
//!   embeddings of t = 0..n+1, keys the frames' tokens; a query sees the
//!   frames of its own or later time steps (as the paper writes it).
//! - C_T = CCA(SelfAttn(F([ψ(T), T_A]))): ψ(T) has time 0, the narration
//!   hidden states T_A time n+1.
//! - C_A = F(A_1..n+1).
//! - The paper's Table 5 ablations are config switches (`causal: false`:
//!   no block mask; `action: false`: the action embeddings zeroed), so an
//!   ablation run goes through the same pipeline and `egopm eval`.

use candle_core::{Device, Module, Tensor};
use serde::{Deserialize, Serialize};

use super::cca::CausalCrossAttention;
use crate::error::{Error, Result};
use crate::model::layers::{linear, Block, Linear, Vars};

/// The same JSON schema as `train/model/stage2/fusion.py`'s `ConditionConfig`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConditionConfig {
    pub vision_width: usize,
    pub text_width: usize,
    pub stage1_width: usize,
    pub width: usize,
    pub heads: usize,
    /// Observed states t = 0..n (n + 1 of them).
    pub states: usize,
    /// The pooling of Φ_V's patch grid the vision tokens come at (the
    /// teacher Stage I's: 2, 17 tokens a frame), whatever the Stage I
    /// beside it reads. Written only when not 2.
    #[serde(default = "two", skip_serializing_if = "is_two")]
    pub vision_pool: usize,
    /// Ablation (paper Table 5): false drops the CCAs' block mask, every
    /// query attending to every time step. Written only when false.
    #[serde(default = "yes", skip_serializing_if = "is_yes")]
    pub causal: bool,
    /// Ablation: false zeroes the action embeddings (no action condition:
    /// C_A and the CCA queries carry none). Written only when false.
    #[serde(default = "yes", skip_serializing_if = "is_yes")]
    pub action: bool,
}

fn yes() -> bool {
    true
}

fn two() -> usize {
    2
}

fn is_two(v: &usize) -> bool {
    *v == 2
}

fn is_yes(b: &bool) -> bool {
    *b
}

/// F, the self-attention blocks and the two CCAs.
#[derive(Debug, Clone)]
pub struct Conditioner {
    vis_proj: Linear,
    text_proj: Linear,
    narr_proj: Linear,
    act_proj: Linear,
    query_proj: Linear,
    time_embed: Tensor,
    vis_attn: Block,
    text_attn: Block,
    vis_cca: CausalCrossAttention,
    text_cca: CausalCrossAttention,
    pub cfg: ConditionConfig,
}

impl Conditioner {
    pub fn new(cfg: &ConditionConfig, vb: &Vars) -> Result<Self> {
        let w = cfg.width;
        if cfg.heads == 0 || w % cfg.heads != 0 || cfg.states == 0 || cfg.states > 64 || cfg.vision_pool == 0 {
            return Err(Error::Invalid(format!("condition config: bad sizes {cfg:?}")));
        }
        Ok(Conditioner {
            vis_proj: linear(cfg.vision_width, w, &vb.pp("vis_proj"))?,
            text_proj: linear(cfg.text_width, w, &vb.pp("text_proj"))?,
            narr_proj: linear(cfg.stage1_width, w, &vb.pp("narr_proj"))?,
            act_proj: linear(cfg.stage1_width, w, &vb.pp("act_proj"))?,
            query_proj: linear(cfg.stage1_width, w, &vb.pp("query_proj"))?,
            time_embed: vb.get((cfg.states + 1, w), "time_embed")?,
            vis_attn: Block::new(w, cfg.heads, 4, &vb.pp("vis_attn"))?,
            text_attn: Block::new(w, cfg.heads, 4, &vb.pp("text_attn"))?,
            vis_cca: CausalCrossAttention::new(w, w, cfg.heads, &vb.pp("vis_cca"))?,
            text_cca: CausalCrossAttention::new(w, w, cfg.heads, &vb.pp("text_cca"))?,
            cfg: cfg.clone(),
        })
    }

    /// C for one sample.
    ///
    /// # Shapes
    /// `vis`: (states, K, vision_width) (a `[MASK]` frame as zeros); `text`:
    /// (text_width) ψ(T); `narr`: (n, stage1_width) T_A, n >= 1; `actions`:
    /// (states + 1, stage1_width) for t = 0..n+1 -> (1, 2 (states + 1) + states, width).
    pub fn forward(&self, vis: &Tensor, text: &Tensor, narr: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let (s, k, _) = vis.dims3()?;
        let w = self.cfg.width;
        if s != self.cfg.states || actions.dim(0)? != s + 1 || narr.dim(0)? == 0 {
            return Err(Error::Invalid(format!(
                "conditions: {s} frames, {} actions and {} narration tokens; expected {} frames, {} actions, at least 1 token",
                actions.dim(0)?, narr.dim(0)?, self.cfg.states, self.cfg.states + 1
            )));
        }
        let zeroed;
        let actions = if self.cfg.action {
            actions
        } else {
            zeroed = actions.zeros_like()?;
            &zeroed
        };
        let te = &self.time_embed;
        let v = self.vis_proj.forward(vis)?.broadcast_add(&te.narrow(0, 0, s)?.unsqueeze(1)?)?; // (s, K, w)
        let v = self.vis_attn.forward(&v.reshape((1, s * k, w))?, false)?;
        let q = self.query_proj.forward(actions)?.unsqueeze(0)?; // (1, s + 1, w)
        // without the block mask every query is t = 0's, which sees every time step
        let q_time: Vec<usize> = (0..=s).map(|t| if self.cfg.causal { t } else { 0 }).collect();
        let kv_time: Vec<usize> = (0..s).flat_map(|t| std::iter::repeat_n(t, k)).collect();
        let c_v = self.vis_cca.forward(&q, &v, &q_time, &kv_time)?;
        let n = narr.dim(0)?;
        let t0 = self.text_proj.forward(&text.unsqueeze(0)?)?.broadcast_add(&te.narrow(0, 0, 1)?)?; // (1, w)
        let tn = self.narr_proj.forward(narr)?.broadcast_add(&te.narrow(0, s, 1)?)?; // (n, w)
        let tt = self.text_attn.forward(&Tensor::cat(&[&t0, &tn], 0)?.unsqueeze(0)?, false)?;
        let t_time: Vec<usize> = std::iter::once(0).chain(std::iter::repeat_n(s, n)).collect();
        let c_t = self.text_cca.forward(&q, &tt, &q_time, &t_time)?;
        let c_a = self.act_proj.forward(&actions.narrow(0, 1, s)?)?.unsqueeze(0)?;
        Ok(Tensor::cat(&[&c_v, &c_t, &c_a], 1)?.to_device(&Device::Cpu)?)
    }
}
