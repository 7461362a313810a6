//! Stage II's denoising UNet ε_θ over VAE latents, conditioned on the fused
//! conditions C through cross-attention (paper, Method, "Frame Prediction").
//! Mirror: `train/unet.py`; the module tree is the weight names.
//!
//! Input: the noisy latent z_t concatenated with the last observed frame's
//! latent z_n, the timestep, and C (b, n_c, cond_width). Two resolutions:
//! residual blocks with GroupNorm and a timestep embedding; at the lower
//! resolution and the middle, transformer blocks (self-attention,
//! cross-attention to C, MLP).

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{conv2d, group_norm, layer_norm, linear, Conv2d, GroupNorm, LayerNorm, Linear, VarBuilder};

use crate::nn::Conv3;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result as EgoResult};
use crate::nn::{Attention, Mlp, LN_EPS};

/// GroupNorm epsilon on both sides.
pub const GN_EPS: f64 = 1e-5;

/// The same JSON schema as `train/unet.py`'s `UnetConfig`.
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

fn conv3(cin: usize, cout: usize, stride: usize, vb: VarBuilder) -> Result<Conv3> {
    Conv3::new(cin, cout, stride, vb)
}

/// GroupNorm and the SiLU after it, in one pass ([`crate::fast::group_norm`])
/// on f32; candle's `GroupNorm` is the reference and the fallback.
#[derive(Debug, Clone)]
pub struct NormAct {
    norm: GroupNorm,
    groups: usize,
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl NormAct {
    pub fn new(groups: usize, c: usize, vb: VarBuilder) -> Result<Self> {
        let norm = group_norm(groups, c, GN_EPS, vb.clone())?;
        let gamma = vb.get(c, "weight")?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        let beta = vb.get(c, "bias")?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        Ok(NormAct { norm, groups, gamma, beta })
    }

    /// silu(GroupNorm(x)) on (b, c, h, w).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        if x.dtype() != DType::F32 || c != self.gamma.len() {
            return self.reference(x);
        }
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let mut out = vec![0f32; xv.len()];
        for (xi, oi) in xv.chunks_exact(c * h * w).zip(out.chunks_exact_mut(c * h * w)) {
            crate::fast::group_norm(xi, c, h * w, self.groups, &self.gamma, &self.beta, GN_EPS as f32, true, oi);
        }
        Tensor::from_vec(out, (b, c, h, w), x.device())
    }

    /// [`NormAct::forward`] in candle's ops.
    pub fn reference(&self, x: &Tensor) -> Result<Tensor> {
        self.norm.forward(x)?.silu()
    }
}

/// A 1x1 convolution (a residual block's skip when the width changes) as
/// one packed matrix product ([`crate::fast::conv1`]); candle's `Conv2d` is
/// the reference and the fallback.
#[derive(Debug, Clone)]
pub struct Conv1 {
    conv: Conv2d,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Conv1 {
    pub fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        let conv = conv2d(cin, cout, 1, Default::default(), vb)?;
        let weight = conv.weight().to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let bias = match conv.bias() {
            Some(b) => b.to_dtype(DType::F32)?.to_vec1::<f32>()?,
            None => vec![0.0; cout],
        };
        Ok(Conv1 { conv, weight, bias })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, cin, h, w) = x.dims4()?;
        let cout = self.bias.len();
        if x.dtype() != DType::F32 || cin * cout != self.weight.len() {
            return self.conv.forward(x);
        }
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let mut out = vec![0f32; b * cout * h * w];
        let mut packed = crate::fast::Packed::new(0, 0, |_, _| 0.0);
        for (xi, oi) in xv.chunks_exact(cin * h * w).zip(out.chunks_exact_mut(cout * h * w)) {
            crate::fast::conv1(xi, cin, h * w, &self.weight, &self.bias, oi, false, &mut packed);
        }
        Tensor::from_vec(out, (b, cout, h, w), x.device())
    }

    /// candle's convolution.
    pub fn reference(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward(x)
    }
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
    pub fn new(cin: usize, cout: usize, time_dim: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        Ok(ResBlock {
            norm1: NormAct::new(groups, cin, vb.pp("norm1"))?,
            conv1: conv3(cin, cout, 1, vb.pp("conv1"))?,
            time: linear(time_dim, cout, vb.pp("time"))?,
            norm2: NormAct::new(groups, cout, vb.pp("norm2"))?,
            conv2: conv3(cout, cout, 1, vb.pp("conv2"))?,
            skip: if cin != cout { Some(Conv1::new(cin, cout, vb.pp("skip"))?) } else { None },
        })
    }

    /// skip(x) + conv2(silu(norm2(conv1(silu(norm1 x)) + time(temb)))): the
    /// norms with their SiLU, the timestep's bias and the residual fused.
    pub fn forward(&self, x: &Tensor, temb: &Tensor) -> Result<Tensor> {
        let t = self.time.forward(temb)?;
        let fuse = |extra_bias, residual| crate::nn::Fuse { silu: false, extra_bias, residual };
        let h = self.conv1.forward_fused(&self.norm1.forward(x)?, false, fuse(Some(&t), None))?;
        let skip = match &self.skip {
            Some(s) => s.forward(x)?,
            None => x.clone(),
        };
        self.conv2.forward_fused(&self.norm2.forward(&h)?, false, fuse(None, Some(&skip)))
    }

    /// [`ResBlock::forward`] in candle's ops.
    pub fn forward_reference(&self, x: &Tensor, temb: &Tensor) -> Result<Tensor> {
        let t = self.time.forward(temb)?.unsqueeze(2)?.unsqueeze(3)?;
        let h = self.conv1.reference(&self.norm1.reference(x)?)?.broadcast_add(&t)?;
        let h = self.conv2.reference(&self.norm2.reference(&h)?)?;
        match &self.skip {
            Some(s) => s.reference(x)? + h,
            None => x + h,
        }
    }
}

/// Queries from the latent tokens (`q`), keys and values from C (`kv`).
#[derive(Debug, Clone)]
pub struct CrossAttention {
    q: Linear,
    kv: Linear,
    out: Linear,
    heads: usize,
}

impl CrossAttention {
    pub fn new(width: usize, cond_width: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(CrossAttention {
            q: linear(width, width, vb.pp("q"))?,
            kv: linear(cond_width, 2 * width, vb.pp("kv"))?,
            out: linear(width, width, vb.pp("out"))?,
            heads,
        })
    }

    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let nc = cond.dim(1)?;
        let (h, d) = (self.heads, c / self.heads);
        let q = self.q.forward(x)?.reshape((b, n, h, d))?.transpose(1, 2)?.contiguous()?;
        let kv = self.kv.forward(cond)?.reshape((b, nc, 2, h, d))?.permute((2, 0, 3, 1, 4))?;
        let (k, v) = (kv.get(0)?.contiguous()?, kv.get(1)?.contiguous()?);
        let att = (q.matmul(&k.t()?.contiguous()?)? / (d as f64).sqrt())?;
        let y = candle_nn::ops::softmax_last_dim(&att)?.matmul(&v)?;
        self.out.forward(&y.transpose(1, 2)?.reshape((b, n, c))?)
    }
}

/// On (b, c, h, w): tokens + SelfAttn(LN) + CrossAttn(LN, C) + MLP(LN). It
/// runs in the plain loops of [`crate::fast`] (weights packed once here);
/// [`TransformerBlock::forward_reference`] is candle's ops, which the tests
/// compare it with.
#[derive(Debug, Clone)]
pub struct TransformerBlock {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    cross: CrossAttention,
    ln3: LayerNorm,
    mlp: Mlp,
    fast: std::sync::Arc<crate::fast::CrossLayer>,
}

impl TransformerBlock {
    pub fn new(c: usize, cond_width: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        let (ln1, attn, ln2) = (layer_norm(c, LN_EPS, vb.pp("ln1"))?, Attention::new(c, heads, vb.pp("attn"))?,
                                layer_norm(c, LN_EPS, vb.pp("ln2"))?);
        let (cross, ln3, mlp) = (CrossAttention::new(c, cond_width, heads, vb.pp("cross"))?,
                                 layer_norm(c, LN_EPS, vb.pp("ln3"))?, Mlp::new(c, 4 * c, vb.pp("mlp"))?);
        let fast = crate::fast::CrossLayer::new(&ln1, attn.parts(), &ln2, (&cross.q, &cross.kv, &cross.out), &ln3,
                                                mlp.parts(), heads)?;
        Ok(TransformerBlock { ln1, attn, ln2, cross, ln3, mlp, fast: std::sync::Arc::new(fast) })
    }

    /// # Shapes
    /// `x`: (b, c, h, w) f32, `cond`: (b, n_c, cond_width) -> (b, c, h, w).
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let (b, c, hh, ww) = x.dims4()?;
        let (cb, n_c, _) = cond.dims3()?;
        if x.dtype() != DType::F32 || cond.dtype() != DType::F32 || cb != b {
            return self.forward_reference(x, cond);
        }
        let n = hh * ww;
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let cv = cond.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let cw = cv.len() / (b * n_c).max(1);
        let mut out = vec![0f32; xv.len()];
        let mut s = crate::fast::Scratch::default();
        let mut t = vec![0f32; n * c];
        for i in 0..b {
            let img = &xv[i * c * n..][..c * n];
            for ch in 0..c {
                for p in 0..n {
                    t[p * c + ch] = img[ch * n + p];
                }
            }
            self.fast.forward(&mut t, n, &cv[i * n_c * cw..][..n_c * cw], n_c, &mut s)?;
            let o = &mut out[i * c * n..][..c * n];
            for ch in 0..c {
                for p in 0..n {
                    o[ch * n + p] = t[p * c + ch];
                }
            }
        }
        Tensor::from_vec(out, (b, c, hh, ww), x.device())
    }

    /// [`TransformerBlock::forward`] in candle's ops.
    pub fn forward_reference(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let (b, c, hh, ww) = x.dims4()?;
        let t = x.flatten_from(2)?.transpose(1, 2)?.contiguous()?; // (b, hw, c)
        let t = (&t + self.attn.forward(&self.ln1.forward(&t)?, false)?)?;
        let t = (&t + self.cross.forward(&self.ln2.forward(&t)?, cond)?)?;
        let t = (&t + self.mlp.forward(&self.ln3.forward(&t)?)?)?;
        t.transpose(1, 2)?.reshape((b, c, hh, ww))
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
    down1_attn: TransformerBlock,
    mid1: ResBlock,
    mid_attn: TransformerBlock,
    mid2: ResBlock,
    up1: ResBlock,
    up1_attn: TransformerBlock,
    upsample: Conv3,
    up0: ResBlock,
    norm_out: NormAct,
    conv_out: Conv3,
    pub cfg: UnetConfig,
}

impl Unet {
    pub fn new(cfg: &UnetConfig, vb: VarBuilder) -> EgoResult<Self> {
        cfg.validate()?;
        let (c, c2, td, g) = (cfg.channels, 2 * cfg.channels, cfg.time_dim, cfg.groups);
        let cin = cfg.latent_channels * if cfg.concat_last { 2 } else { 1 } + cfg.box_maps;
        let tb = |w: usize, name: &str| TransformerBlock::new(w, cfg.cond_width, cfg.heads, vb.pp(name));
        Ok(Unet {
            time_fc1: linear(c, td, vb.pp("time_fc1"))?,
            time_fc2: linear(td, td, vb.pp("time_fc2"))?,
            conv_in: conv3(cin, c, 1, vb.pp("conv_in"))?,
            down0: ResBlock::new(c, c, td, g, vb.pp("down0"))?,
            downsample: conv3(c, c, 2, vb.pp("downsample"))?,
            down1: ResBlock::new(c, c2, td, g, vb.pp("down1"))?,
            down1_attn: tb(c2, "down1_attn")?,
            mid1: ResBlock::new(c2, c2, td, g, vb.pp("mid1"))?,
            mid_attn: tb(c2, "mid_attn")?,
            mid2: ResBlock::new(c2, c2, td, g, vb.pp("mid2"))?,
            up1: ResBlock::new(2 * c2, c2, td, g, vb.pp("up1"))?,
            up1_attn: tb(c2, "up1_attn")?,
            upsample: conv3(c2, c, 1, vb.pp("upsample"))?,
            up0: ResBlock::new(2 * c, c, td, g, vb.pp("up0"))?,
            norm_out: NormAct::new(g, c, vb.pp("norm_out"))?,
            conv_out: conv3(c, cfg.latent_channels, 1, vb.pp("conv_out"))?,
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
        let u0 = self.upsample.forward_upsampled(&u1)?; // nearest 2x, fused into the convolution
        let u0 = self.up0.forward(&Tensor::cat(&[&u0, &h0], 1)?, &temb)?;
        Ok(self.conv_out.forward(&self.norm_out.forward(&u0)?)?)
    }
}
