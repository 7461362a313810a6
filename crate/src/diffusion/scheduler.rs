//! Diffusion noise schedules for Stage II, as their own small object (never
//! inside the network): DDPM for training (`add_noise`), DDIM for sampling
//! (`set_timesteps`, `step`). Mirror: `train/diffusion/scheduler.py` (same schedule in
//! f64, same leading timestep spacing, η = 0).
//!
//! `strength` < 1 starts from a noised image (image-to-image: the paper
//! starts from the last observed frame): only the last ⌈n·strength⌉ of the
//! n steps run.
//!
//! [`Prediction::Flow`] is rectified flow (flow matching): x_σ = (1 − σ)·x0
//! + σ·ε, the network predicts the velocity ε − x0 at model time σ·T, and
//! sampling takes Euler steps over σ_i = w(s·(1 − i/n)), s the strength and
//! w(u) = shift·u / (1 + (shift − 1)·u). An Euler step is the DDIM step of
//! that path (x_σ' = (1 − σ')·x̂0 + σ'·ε̂), so [`Scheduler::step`] serves both.
//! Times are model times throughout: the integer timesteps of DDPM as f64,
//! or σ·T.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How betas grow over the training timesteps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// Linear in sqrt(beta) (Stable Diffusion's).
    ScaledLinear,
    Linear,
}

/// What the network predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Prediction {
    /// The noise ε (the paper's L_LDM).
    Epsilon,
    /// v = sqrt(ᾱ)·ε − sqrt(1 − ᾱ)·x0.
    V,
    /// x0 itself: with one step, a one-step regression of the next frame
    /// (the baseline the teacher is measured against).
    Sample,
    /// Rectified flow's velocity ε − x0 (the betas are unused).
    Flow,
}

/// The same JSON schema as `train/diffusion/scheduler.py`'s `SchedulerConfig`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchedulerConfig {
    pub train_timesteps: usize,
    pub beta_start: f64,
    pub beta_end: f64,
    pub beta_schedule: BetaSchedule,
    pub prediction: Prediction,
    /// Flow only: the sampling schedule's time shift (module docs).
    #[serde(default = "one")]
    pub shift: f64,
}

fn one() -> f64 {
    1.0
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        SchedulerConfig {
            train_timesteps: 1000,
            beta_start: 0.00085,
            beta_end: 0.012,
            beta_schedule: BetaSchedule::ScaledLinear,
            prediction: Prediction::Epsilon,
            shift: 1.0,
        }
    }
}

/// DDPM/DDIM or flow schedule state.
#[derive(Debug, Clone)]
pub struct Scheduler {
    pub cfg: SchedulerConfig,
    alphas_cumprod: Vec<f64>,
    timesteps: Vec<f64>,
}

impl Scheduler {
    pub fn new(cfg: SchedulerConfig) -> Result<Self> {
        let t = cfg.train_timesteps;
        if !(2..=100_000).contains(&t) {
            return Err(Error::Invalid(format!("scheduler: train_timesteps {t} is not in 2..=100000")));
        }
        if !(0.0 < cfg.beta_start && cfg.beta_start < cfg.beta_end && cfg.beta_end < 1.0) {
            return Err(Error::Invalid(format!(
                "scheduler: need 0 < beta_start < beta_end < 1, got {} and {}",
                cfg.beta_start, cfg.beta_end
            )));
        }
        if !(cfg.shift > 0.0 && cfg.shift.is_finite()) {
            return Err(Error::Invalid(format!("scheduler: shift must be positive, got {}", cfg.shift)));
        }
        let lin = |a: f64, b: f64, i: usize| a + (b - a) * i as f64 / (t - 1) as f64;
        let mut acc = 1.0;
        let alphas_cumprod = (0..t)
            .map(|i| {
                let beta = match cfg.beta_schedule {
                    BetaSchedule::ScaledLinear => lin(cfg.beta_start.sqrt(), cfg.beta_end.sqrt(), i).powi(2),
                    BetaSchedule::Linear => lin(cfg.beta_start, cfg.beta_end, i),
                };
                acc *= 1.0 - beta;
                acc
            })
            .collect();
        Ok(Scheduler { cfg, alphas_cumprod, timesteps: Vec::new() })
    }

    fn flow(&self) -> bool {
        self.cfg.prediction == Prediction::Flow
    }

    /// ᾱ_t.
    pub fn alpha_bar(&self, t: usize) -> Result<f64> {
        self.alphas_cumprod.get(t).copied().ok_or_else(|| {
            Error::Invalid(format!("timestep {t} is outside 0..{}", self.cfg.train_timesteps))
        })
    }

    /// The signal and noise coefficients (a, b) of x_t = a·x0 + b·ε at model
    /// time `t` (a negative time is the clean end, (1, 0)).
    fn coefficients(&self, t: f64) -> Result<(f64, f64)> {
        if t < 0.0 {
            return Ok((1.0, 0.0));
        }
        if self.flow() {
            let s = (t / self.cfg.train_timesteps as f64) as f32 as f64; // PyTorch computes σ in f32
            if s > 1.0 {
                return Err(Error::Invalid(format!("model time {t} is past the schedule's end")));
            }
            return Ok((1.0 - s, s));
        }
        if t.fract() != 0.0 {
            return Err(Error::Invalid(format!("timestep {t} is not an integer")));
        }
        let a = self.alpha_bar(t as usize)? as f32 as f64; // PyTorch casts ᾱ to f32 first
        Ok((a.sqrt(), (1.0 - a).sqrt()))
    }

    /// Chooses `n` steps. DDIM: trailing spacing, t_i = ⌊T − i·T/n + ½⌋ − 1
    /// (one step starts at T − 1), and with `strength` < 1 only the last
    /// ⌈n·strength⌉ of them. Flow: n times σ_i·T (module docs), starting at
    /// σ = w(strength). Returns them, noisiest first.
    pub fn set_timesteps(&mut self, n: usize, strength: f64) -> Result<&[f64]> {
        let t = self.cfg.train_timesteps;
        if !(1..=t).contains(&n) {
            return Err(Error::Invalid(format!("steps must be in 1..={t}, got {n}")));
        }
        if !(strength > 0.0 && strength <= 1.0) {
            return Err(Error::Invalid(format!("strength must be in (0, 1], got {strength}")));
        }
        self.timesteps = if self.flow() {
            let sh = self.cfg.shift;
            (0..n)
                .map(|i| {
                    let u = strength * (1.0 - i as f64 / n as f64);
                    sh * u / (1.0 + (sh - 1.0) * u) * t as f64
                })
                .collect()
        } else {
            let all: Vec<f64> =
                (0..n).map(|i| (t as f64 - i as f64 * t as f64 / n as f64 + 0.5).floor() - 1.0).collect();
            let keep = ((n as f64 * strength).ceil() as usize).clamp(1, n);
            all[n - keep..].to_vec()
        };
        Ok(&self.timesteps)
    }

    /// The current schedule.
    pub fn timesteps(&self) -> &[f64] {
        &self.timesteps
    }

    /// The forward process at model time `t`: sqrt(ᾱ_t)·x0 + sqrt(1 − ᾱ_t)·noise
    /// (flow: (1 − σ)·x0 + σ·noise).
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, t: f64) -> Result<Tensor> {
        let (a, b) = if self.flow() {
            self.coefficients(t)?
        } else {
            let a = self.alpha_bar(t.max(0.0) as usize)?;
            (a.sqrt(), (1.0 - a).sqrt())
        };
        Ok(((x0 * a)? + (noise * b)?)?)
    }

    /// (x0, ε) implied by the network output at model time `t`.
    pub fn pred_x0(&self, out: &Tensor, t: f64, x_t: &Tensor) -> Result<(Tensor, Tensor)> {
        let (sa, sb) = self.coefficients(t)?;
        Ok(match self.cfg.prediction {
            Prediction::Epsilon => (((x_t - (out * sb)?)? / sa)?, out.clone()),
            Prediction::V => (((x_t * sa)? - (out * sb)?)?, ((out * sa)? + (x_t * sb)?)?),
            Prediction::Sample => (out.clone(), ((x_t - (out * sa)?)? / sb)?),
            Prediction::Flow => ((x_t - (out * sb)?)?, (x_t + (out * sa)?)?),
        })
    }

    /// One DDIM step (η = 0; flow: one Euler step) from `t` to the next
    /// scheduled time. Returns (x_prev, predicted x0).
    pub fn step(&self, out: &Tensor, t: f64, x_t: &Tensor) -> Result<(Tensor, Tensor)> {
        let i = self
            .timesteps
            .iter()
            .position(|&s| s == t)
            .ok_or_else(|| Error::Invalid(format!("timestep {t} is not in the schedule; call set_timesteps first")))?;
        let (x0, eps) = self.pred_x0(out, t, x_t)?;
        let (a, b) = self.coefficients(self.timesteps.get(i + 1).copied().unwrap_or(-1.0))?;
        Ok((((&x0 * a)? + (&eps * b)?)?, x0))
    }
}
