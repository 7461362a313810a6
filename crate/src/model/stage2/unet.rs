//! Stage II's denoising UNet ε_θ over VAE latents, conditioned on the fused
//! conditions C through cross-attention (paper, Method, "Frame Prediction").
//! Mirror: `train/model/stage2/unet.py`; the module tree is the weight names.
//!
//! Input: the noisy latent z_t concatenated with the last observed frame's
//! latent z_n, the timestep, and C (b, n_c, cond_width). Two resolutions:
//! residual blocks with GroupNorm and a timestep embedding; at the lower
//! resolution and the middle, transformer blocks (self-attention,
//! cross-attention to C, MLP).

use candle_core::{DType, Device, Module, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result as EgoResult};
use crate::model::layers::{linear, Conv1, Conv3, CrossBlock, Fuse, Linear, NormAct, Vars};

/// The same JSON schema as `train/model/stage2/unet.py`'s `UnetConfig`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    pub latent_channels: usize,
    /// z_n is concatenated to the input.
    pub concat_last: bool,
    /// 0, or 2: the last and the next action's boxes as input maps
    /// ([`box_map`]); absent in files from before the maps (= 0).
    #[serde(default)]
    pub box_maps: usize,
    /// Width at full latent resolution (twice this at half).
    pub channels: usize,
    pub cond_width: usize,
    pub heads: usize,
    pub groups: usize,
    pub time_dim: usize,
}

impl UnetConfig {
    pub fn validate(&self) -> EgoResult<()> {
        let c = self.channels;
        let sizes = [self.latent_channels, c, self.cond_width, self.heads, self.groups, self.time_dim];
        if sizes.iter().any(|&v| v == 0 || v > 1 << 14) {
            return Err(Error::Invalid(format!("unet config: sizes must be in 1..=16384: {sizes:?}")));
        }
        if self.box_maps != 0 && self.box_maps != 2 {
            return Err(Error::Invalid(format!("unet config: box_maps is 0 or 2, not {}", self.box_maps)));
        }
        if c % self.groups != 0 || (2 * c) % self.heads != 0 || c % 2 != 0 {
            return Err(Error::Invalid(format!(
                "unet config: channels {c} must be even and divisible by groups {} and 2c by heads {}",
                self.groups, self.heads
            )));
        }
        Ok(())
    }
}

/// An action vector's boxes painted at `size`²: for each cell the largest
/// fraction of it that a present box (presence > 0.5) covers (`n_boxes`
/// boxes, then their presences, as `stage1::action_vector` lays them out;
/// `None`, an unknown action, paints nothing). Row-major, y then x.
pub fn box_map(action: Option<&[f32]>, size: usize, n_boxes: usize) -> Vec<f32> {
    let mut m = vec![0f32; size * size];
    let Some(a) = action else { return m };
    if a.len() < 5 * n_boxes || size == 0 {
        return m;
    }
    let cover = |a0: f32, a1: f32, k: usize| {
        let (lo, hi) = (k as f32 / size as f32, (k + 1) as f32 / size as f32);
        ((a1.min(hi) - a0.max(lo)).max(0.0)) * size as f32
    };
    for b in 0..n_boxes {
        if a[4 * n_boxes + b] <= 0.5 {
            continue;
        }
        let bx: Vec<f32> = a[4 * b..4 * b + 4].iter().map(|v| if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 }).collect();
        for y in 0..size {
            let cy = cover(bx[1], bx[3], y);
            if cy == 0.0 {
                continue;
            }
            for x in 0..size {
                let v = cy * cover(bx[0], bx[2], x);
                if v > m[y * size + x] {
                    m[y * size + x] = v;
                }
            }
        }
    }
    m
}

/// (b,) timesteps -> (b, dim): [cos(t f_k), sin(t f_k)], f_k = 10000^(-k/(dim/2)).
pub fn timestep_embedding(t: &[f32], dim: usize, device: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let mut v = Vec::with_capacity(t.len() * dim);
    for &ti in t {
        let f = |k: usize| ((-(10000f32.ln()) * k as f32 / half as f32).exp()) * ti;
        v.extend((0..half).map(|k| f(k).cos()));
        v.extend((0..half).map(|k| f(k).sin()));
    }
    Tensor::from_vec(v, (t.len(), dim), device)
}

#[derive(Debug, Clone)]
pub struct ResBlock {
    norm1: NormAct,
    conv1: Conv3,
    time: Linear,
    norm2: NormAct,
    conv2: Conv3,
    skip: Option<Conv1>,
}

impl ResBlock {
    pub fn new(cin: usize, cout: usize, time_dim: usize, groups: usize, vb: &Vars) -> Result<Self> {
        Ok(ResBlock {
            norm1: NormAct::new(groups, cin, &vb.pp("norm1"))?,
            conv1: Conv3::new(cin, cout, 1, &vb.pp("conv1"))?,
            time: linear(time_dim, cout, &vb.pp("time"))?,
            norm2: NormAct::new(groups, cout, &vb.pp("norm2"))?,
            conv2: Conv3::new(cout, cout, 1, &vb.pp("conv2"))?,
            skip: if cin != cout { Some(Conv1::new(cin, cout, &vb.pp("skip"))?) } else { None },
        })
    }

    /// skip(x) + conv2(silu(norm2(conv1(silu(norm1 x)) + time(temb)))): the
    /// norms with their SiLU, the timestep's bias and the residual fused.
    pub fn forward(&self, x: &Tensor, temb: &Tensor) -> Result<Tensor> {
        let t = self.time.forward(temb)?;
        let fuse = |extra_bias, residual| Fuse { silu: false, extra_bias, residual };
        let h = self.conv1.forward_fused(&self.norm1.forward(x)?, false, fuse(Some(&t), None))?;
        let skip = match &self.skip {
            Some(s) => s.forward(x)?,
            None => x.clone(),
        };
        self.conv2.forward_fused(&self.norm2.forward(&h)?, false, fuse(None, Some(&skip)))
    }

}

/// ε_θ.
#[derive(Debug, Clone)]
pub struct Unet {
    time_fc1: Linear,
    time_fc2: Linear,
    conv_in: Conv3,
    down0: ResBlock,
    downsample: Conv3,
    down1: ResBlock,
    down1_attn: CrossBlock,
    mid1: ResBlock,
    mid_attn: CrossBlock,
    mid2: ResBlock,
    up1: ResBlock,
    up1_attn: CrossBlock,
    upsample: Conv3,
    up0: ResBlock,
    norm_out: NormAct,
    conv_out: Conv3,
    pub cfg: UnetConfig,
}

impl Unet {
    pub fn new(cfg: &UnetConfig, vb: &Vars) -> EgoResult<Self> {
        cfg.validate()?;
        let (c, c2, td, g) = (cfg.channels, 2 * cfg.channels, cfg.time_dim, cfg.groups);
        let cin = cfg.latent_channels * if cfg.concat_last { 2 } else { 1 } + cfg.box_maps;
        let tb = |w: usize, name: &str| CrossBlock::new(w, cfg.cond_width, cfg.heads, &vb.pp(name));
        Ok(Unet {
            time_fc1: linear(c, td, &vb.pp("time_fc1"))?,
            time_fc2: linear(td, td, &vb.pp("time_fc2"))?,
            conv_in: Conv3::new(cin, c, 1, &vb.pp("conv_in"))?,
            down0: ResBlock::new(c, c, td, g, &vb.pp("down0"))?,
            downsample: Conv3::new(c, c, 2, &vb.pp("downsample"))?,
            down1: ResBlock::new(c, c2, td, g, &vb.pp("down1"))?,
            down1_attn: tb(c2, "down1_attn")?,
            mid1: ResBlock::new(c2, c2, td, g, &vb.pp("mid1"))?,
            mid_attn: tb(c2, "mid_attn")?,
            mid2: ResBlock::new(c2, c2, td, g, &vb.pp("mid2"))?,
            up1: ResBlock::new(2 * c2, c2, td, g, &vb.pp("up1"))?,
            up1_attn: tb(c2, "up1_attn")?,
            upsample: Conv3::new(c2, c, 1, &vb.pp("upsample"))?,
            up0: ResBlock::new(2 * c, c, td, g, &vb.pp("up0"))?,
            norm_out: NormAct::new(g, c, &vb.pp("norm_out"))?,
            conv_out: Conv3::new(c, cfg.latent_channels, 1, &vb.pp("conv_out"))?,
            cfg: cfg.clone(),
        })
    }

    /// # Shapes
    /// `z_t`, `z_last`: (b, C, S, S); `t`: b timesteps; `cond`: (b, n_c,
    /// cond_width); `maps`: (b, box_maps, S, S) where the config has them
    /// -> the prediction (ε or v), (b, C, S, S).
    pub fn forward(
        &self,
        z_t: &Tensor,
        t: &[f32],
        cond: &Tensor,
        z_last: Option<&Tensor>,
        maps: Option<&Tensor>,
    ) -> EgoResult<Tensor> {
        let b = z_t.dim(0)?;
        if t.len() != b {
            return Err(Error::Invalid(format!("{} timesteps for a batch of {b}", t.len())));
        }
        let temb = timestep_embedding(t, self.cfg.channels, z_t.device())?.to_dtype(DType::F32)?;
        let temb = self.time_fc2.forward(&self.time_fc1.forward(&temb)?.silu()?)?;
        let x = match (self.cfg.concat_last, z_last) {
            (true, Some(z)) => Tensor::cat(&[z_t, z], 1)?,
            (true, None) => return Err(Error::Invalid("this UNet needs the last frame's latent".into())),
            (false, _) => z_t.clone(),
        };
        let x = match (self.cfg.box_maps, maps) {
            (0, _) => x,
            (n, Some(m)) if m.dim(1)? == n => Tensor::cat(&[&x, m], 1)?,
            (n, _) => return Err(Error::Invalid(format!("this UNet takes {n} box maps"))),
        };
        let h0 = self.down0.forward(&self.conv_in.forward(&x)?, &temb)?;
        let h1 = self.down1_attn.forward(&self.down1.forward(&self.downsample.forward(&h0)?, &temb)?, cond)?;
        let m = self.mid2.forward(&self.mid_attn.forward(&self.mid1.forward(&h1, &temb)?, cond)?, &temb)?;
        let u1 = self.up1_attn.forward(&self.up1.forward(&Tensor::cat(&[&m, &h1], 1)?, &temb)?, cond)?;
        let u0 = self.upsample.forward_fused(&u1, true, Fuse::default())?; // nearest 2x, fused into the convolution
        let u0 = self.up0.forward(&Tensor::cat(&[&u0, &h0], 1)?, &temb)?;
        Ok(self.conv_out.forward(&self.norm_out.forward(&u0)?)?)
    }
}
