//! The blind baseline of the Stage I evaluation: an MLP that sees only the
//! two past hand boxes, the task and the time index (no pixels, no prompt)
//! and predicts the first hand box at t = 2 and t = 3 as offsets from the box
//! at t = 1. Mirror: `train/model/stage1/blind.py`.

use candle_core::{Device, Module, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::model::layers::Vars;
use crate::model::stage1::Mlp3;
use crate::io::weights::WeightFile;

/// The same JSON schema as `train/model/stage1/blind.py`'s `BlindConfig`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlindConfig {
    pub n_tasks: usize,
    pub hidden: usize,
    /// The time index (frames) is multiplied by this.
    pub time_scale: f32,
}

impl BlindConfig {
    pub fn d_in(&self) -> usize {
        4 + 1 + 4 + self.n_tasks + 1
    }
}

/// The blind box-only model.
#[derive(Debug, Clone)]
pub struct Blind {
    mlp: Mlp3,
    pub cfg: BlindConfig,
}

impl Blind {
    pub const KIND: &'static str = "blind";

    pub fn new(cfg: &BlindConfig, vb: &Vars) -> Result<Self> {
        if cfg.n_tasks == 0 || cfg.hidden == 0 || cfg.n_tasks > 4096 || cfg.hidden > 1 << 16 {
            return Err(Error::Invalid(format!("blind config: bad sizes {cfg:?}")));
        }
        Ok(Blind { mlp: Mlp3::new(cfg.d_in(), cfg.hidden, 8, &vb.pp("mlp"))?, cfg: cfg.clone() })
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        let wf = WeightFile::parse(bytes, name, Self::KIND)?;
        let cfg: BlindConfig = wf.config(name)?;
        Blind::new(&cfg, &wf.vars()?)
    }

    /// Boxes at t = 2 and t = 3 from the box at t = 0 (if any), the box at
    /// t = 1, the task index and the frame index of t = 1 in its episode.
    pub fn predict(&self, box0: Option<[f32; 4]>, box1: [f32; 4], task: usize, time_index: usize) -> Result<[[f32; 4]; 2]> {
        if task >= self.cfg.n_tasks {
            return Err(Error::Invalid(format!("task {task} out of range (the model knows {})", self.cfg.n_tasks)));
        }
        let mut x = Vec::with_capacity(self.cfg.d_in());
        x.extend(box0.unwrap_or(box1));
        x.push(if box0.is_some() { 1.0 } else { 0.0 });
        x.extend(box1);
        x.extend((0..self.cfg.n_tasks).map(|k| if k == task { 1.0 } else { 0.0 }));
        x.push(time_index as f32 * self.cfg.time_scale);
        let n = x.len();
        let y = self.mlp.forward(&Tensor::from_vec(x, (1, n), &Device::Cpu)?)?.flatten_all()?.to_vec1::<f32>()?;
        let mut out = [[0f32; 4]; 2];
        for s in 0..2 {
            for k in 0..4 {
                out[s][k] = (box1[k] + y[4 * s + k] * 0.1).clamp(0.0, 1.0);
            }
        }
        Ok(out)
    }
}
