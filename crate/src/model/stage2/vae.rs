//! Stage II's autoencoder (encoder E, decoder D). Mirror: `train/model/stage2/vae.py`.
//!
//! S x S RGB in [0, 1] -> S/2^L x S/2^L x `latent_channels` latents through L
//! 2x downsamplings (`enc_channels` lists L + 1 widths, full resolution
//! first: three for 64x64 -> 16x16, four for 128x128 -> 16x16; k leading
//! widths of 0 skip those resolutions: the frame's 2^k x 2^k pixel blocks
//! become channels, a pixel unshuffle, and the first convolution runs at
//! 1/2^k resolution, the student's encoder; the others are stride-2
//! convolutions), and back
//! through L nearest-neighbour upsamplings (`dec_channels`, from the latent
//! resolution up; with a last width of 0, L - 1, and the last convolution
//! draws each half-resolution cell's 2x2 pixels: a pixel shuffle, no
//! convolution at full resolution; the student's decoder); residual blocks
//! are conv-SiLU-conv without normalization (as
//! TAESD), so the decoder can draw a preview at every denoising step.
//! `encode` returns the scaled latent mean; `decode` undoes the scaling.
//!
//! With `composite` (the student's decoder), the decoded frame is laid over
//! the last observed frame through a per-pixel mask, as video predictors
//! composite the previous frame (Finn et al. 2016, CDNA): out = last + m ⊙
//! (y − last), m = σ(conv3x3([y − last, |y − last|]) + the decoder's own mask
//! logit, pixel-shuffled beside its colours). The decoder also reads the
//! latents' change z − z_last (its first convolution takes both), which
//! says where something moved. What did not move is copied from the last
//! frame. [`Vae::decode_over`] takes the last frame and its latents;
//! [`Vae::decode`] (none: reconstructions) takes the change as zero and
//! returns y.

use candle_core::{Module, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result as EgoResult};
use crate::io::weights::WeightFile;
use crate::kernels::tail;
use crate::model::layers::{with_f32s, Conv3, Fuse, Vars, SILU};

/// The same JSON schema as `train/model/stage2/vae.py`'s `VaeConfig`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
    pub image_size: usize,
    pub latent_channels: usize,
    /// Widths at each resolution, full first (the decoder's listed from the
    /// latents up; its full-resolution width 0: a pixel-shuffle output; the
    /// encoder's leading widths 0: a pixel-unshuffled input).
    pub enc_channels: Vec<usize>,
    pub dec_channels: Vec<usize>,
    /// Latents are multiplied by this before diffusion.
    pub scaling_factor: f64,
    /// The decoder composites over the last observed frame (pixel-shuffle
    /// decoders only). Written only when true.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub composite: bool,
}

impl VaeConfig {
    pub fn validate(&self) -> EgoResult<()> {
        let bad = |m: String| Err(Error::Invalid(format!("vae config: {m}")));
        let n = self.enc_channels.len();
        if !(3..=5).contains(&n) || self.dec_channels.len() != n {
            return bad(format!(
                "enc_channels and dec_channels need the same number of widths, 3 to 5 (here {n} and {})",
                self.dec_channels.len()
            ));
        }
        let k = self.unshuffled();
        if self.enc_channels[..k].iter().any(|&c| c != 0) || self.enc_channels[k..].contains(&0) {
            return bad("the encoder's widths of 0 must lead, and its last width be positive".into());
        }
        let all = self.enc_channels[k..].iter().chain(&self.dec_channels[..n - 1]).chain([&self.latent_channels, &self.image_size]);
        if self.dec_channels[n - 1] > 4096 {
            return bad("sizes must be in 1..=4096 (the last decoder width may be 0)".into());
        }
        if all.clone().any(|&c| c == 0 || c > 4096) {
            return bad("sizes must be in 1..=4096".into());
        }
        if self.image_size % (1 << self.levels()) != 0 {
            return bad(format!("image_size {} is not a multiple of {}", self.image_size, 1 << self.levels()));
        }
        if !(self.scaling_factor > 0.0 && self.scaling_factor.is_finite()) {
            return bad("scaling_factor must be positive".into());
        }
        if self.composite && self.dec_channels[n - 1] != 0 {
            return bad("composite needs the pixel-shuffle decoder (a last decoder width of 0)".into());
        }
        Ok(())
    }

    /// The number of 2x downsamplings between the frame and its latents.
    pub fn levels(&self) -> usize {
        self.enc_channels.len().saturating_sub(1)
    }

    /// The encoder's leading resolutions without a convolution (its widths of 0).
    pub fn unshuffled(&self) -> usize {
        let n = self.enc_channels.len().saturating_sub(1);
        self.enc_channels[..n].iter().take_while(|&&c| c == 0).count()
    }

    pub fn latent_size(&self) -> usize {
        self.image_size >> self.levels()
    }
}

fn conv(cin: usize, cout: usize, stride: usize, vb: &Vars) -> Result<Conv3> {
    Conv3::new(cin, cout, stride, &vb)
}

/// x + conv2(silu(conv1(silu(x)))).
#[derive(Debug, Clone)]
pub struct ResBlock {
    conv1: Conv3,
    conv2: Conv3,
}

impl ResBlock {
    pub fn new(c: usize, vb: &Vars) -> Result<Self> {
        Ok(ResBlock { conv1: conv(c, c, 1, &vb.pp("conv1"))?, conv2: conv(c, c, 1, &vb.pp("conv2"))? })
    }
}

impl Module for ResBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // each SiLU fused into the next convolution's packing, the residual into its output
        self.conv2.forward_fused(&self.conv1.forward_fused(x, false, SILU)?, false, Fuse { residual: Some(x), ..SILU })
    }
}

/// E.
#[derive(Debug, Clone)]
pub struct Encoder {
    /// The input's pixel blocks rearranged into channels first (2^k; 1: none).
    unshuffle: usize,
    conv_in: Conv3,
    /// block_k, at the first convolved resolution.
    first: ResBlock,
    /// (down_i, block_i) for i = k+1..=L.
    downs: Vec<(Conv3, ResBlock)>,
    conv_out: Conv3,
}

impl Encoder {
    pub fn new(cfg: &VaeConfig, vb: &Vars) -> Result<Self> {
        let c = &cfg.enc_channels;
        let k = cfg.unshuffled();
        Ok(Encoder {
            unshuffle: 1 << k,
            conv_in: conv(3 << (2 * k), c[k], 1, &vb.pp("conv_in"))?,
            first: ResBlock::new(c[k], &vb.pp(format!("block{k}")))?,
            downs: (k + 1..c.len())
                .map(|i| Ok((conv(c[i - 1], c[i], 2, &vb.pp(format!("down{i}")))?, ResBlock::new(c[i], &vb.pp(format!("block{i}")))?)))
                .collect::<Result<_>>()?,
            conv_out: conv(c[c.len() - 1], 2 * cfg.latent_channels, 1, &vb.pp("conv_out"))?,
        })
    }

    /// # Shapes
    /// (b, 3, S, S) in [0, 1] -> (mean, logvar), each (b, C, S/2^L, S/2^L).
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = pixel_unshuffle(&x.affine(2.0, -1.0)?, self.unshuffle)?;
        let mut h = self.first.forward(&self.conv_in.forward(&x)?)?;
        for (down, block) in &self.downs {
            h = block.forward(&down.forward_fused(&h, false, SILU)?)?;
        }
        let out = self.conv_out.forward_fused(&h, false, SILU)?;
        let c = out.dim(1)? / 2;
        Ok((out.narrow(1, 0, c)?, out.narrow(1, c, c)?.clamp(-30.0, 20.0)?))
    }
}

/// (b, c, H, W) -> (b, c·r², H/r, W/r), channel c·r² + i·r + j holding
/// pixel (r·y + i, r·x + j) of channel c (torch's `pixel_unshuffle`).
fn pixel_unshuffle(x: &Tensor, r: usize) -> Result<Tensor> {
    if r == 1 {
        return Ok(x.clone());
    }
    let (b, c, h, w) = x.dims4()?;
    if h % r != 0 || w % r != 0 {
        candle_core::bail!("pixel_unshuffle: a {h}x{w} frame is not a multiple of {r}");
    }
    x.reshape((b * c, h / r, r, w / r, r))?.permute((0, 2, 4, 1, 3))?.contiguous()?.reshape((b, c * r * r, h / r, w / r))
}

/// D.
#[derive(Debug, Clone)]
pub struct Decoder {
    conv_in: Conv3,
    block0: ResBlock,
    /// (up_i, block_i), each after a 2x upsampling: L of them, or L - 1 for
    /// a pixel-shuffle output (no full-resolution stage).
    ups: Vec<(Conv3, ResBlock)>,
    /// The last convolution's output is pixel-shuffled.
    shuffle: bool,
    conv_out: Conv3,
    /// The composite's mask convolution (6 -> 1), for a composite decoder.
    mask: Option<Conv3>,
}

impl Decoder {
    pub fn new(cfg: &VaeConfig, vb: &Vars) -> Result<Self> {
        let c = &cfg.dec_channels;
        let shuffle = c[c.len() - 1] == 0;
        let n_ups = if shuffle { c.len() - 2 } else { c.len() - 1 };
        let ups = (1..=n_ups)
            .map(|i| Ok((conv(c[i - 1], c[i], 1, &vb.pp(format!("up{i}")))?, ResBlock::new(c[i], &vb.pp(format!("block{i}")))?)))
            .collect::<Result<_>>()?;
        let out = match (shuffle, cfg.composite) {
            (true, true) => 16, // 12 colours and 4 mask logits, pixel-shuffled
            (true, false) => 12,
            _ => 3,
        };
        let mask = cfg.composite.then(|| conv(6, 1, 1, &vb.pp("mask"))).transpose()?;
        Ok(Decoder {
            // a composite decoder reads [z, z - z_last]
            conv_in: conv(cfg.latent_channels * if cfg.composite { 2 } else { 1 }, c[0], 1, &vb.pp("conv_in"))?,
            block0: ResBlock::new(c[0], &vb.pp("block0"))?,
            ups,
            shuffle,
            conv_out: conv(c[n_ups], out, 1, &vb.pp("conv_out"))?,
            mask,
        })
    }

    /// The last convolution's output (b, 16, S/2, S/2) for a composite
    /// decoder (12 colour and 4 mask-logit channels, to be pixel-shuffled),
    /// (b, 12, S/2, S/2) for a pixel-shuffle one, else (b, 3, S, S); `dz`
    /// the latents' change since the last frame (a composite decoder's
    /// input; `None`: zero).
    fn last_conv(&self, z: &Tensor, dz: Option<&Tensor>) -> Result<Tensor> {
        let input = match (&self.mask, dz) {
            (Some(_), Some(dz)) => Tensor::cat(&[z, dz], 1)?,
            (Some(_), None) => Tensor::cat(&[z, &z.zeros_like()?], 1)?,
            (None, _) => z.clone(),
        };
        // SiLU, then each upsampling fused into the next convolution's input padding
        let mut h = self.block0.forward(&self.conv_in.forward(&input)?)?;
        for (up, block) in &self.ups {
            h = block.forward(&up.forward_fused(&h, true, SILU)?)?;
        }
        self.conv_out.forward_fused(&h, false, SILU)
    }

    /// # Shapes
    /// (b, C, S/2^L, S/2^L) -> (b, 3, S, S) in [0, 1]; with `last` (the frame
    /// before, (b, 3, S, S), and its unscaled latents) composited over it
    /// when the decoder composites. The pixel shuffle, the mapping to [0, 1],
    /// the mask and the blend are one pass ([`crate::kernels::tail`]).
    pub fn forward_over(&self, z: &Tensor, last: Option<(&Tensor, &Tensor)>) -> Result<Tensor> {
        let dz = match last {
            Some((_, z_last)) if self.mask.is_some() => Some((z - z_last)?),
            _ => None,
        };
        let y = self.last_conv(z, dz.as_ref())?;
        let (b, c, h, w) = y.dims4()?;
        let r = if self.shuffle { 2 } else { 1 };
        let (oh, ow) = (r * h, r * w);
        let mut out = vec![0f32; b * 3 * oh * ow];
        let frames = out.chunks_exact_mut(3 * oh * ow);
        match (&self.mask, last) {
            (Some(mask), Some((last, _))) => {
                if last.dims() != [b, 3, oh, ow] {
                    candle_core::bail!("the last frame is {:?}; the decoder draws {:?}", last.dims(), [b, 3, oh, ow]);
                }
                with_f32s(&y, |yv| {
                    with_f32s(last, |lv| {
                        for ((yi, li), o) in yv.chunks_exact(c * h * w).zip(lv.chunks_exact(3 * oh * ow)).zip(frames) {
                            tail::lay_over(yi, h, w, li, mask.weights(), o);
                        }
                    })
                })??;
            }
            _ => with_f32s(&y, |yv| {
                for (yi, o) in yv.chunks_exact(c * h * w).zip(frames) {
                    tail::frame(yi, r, h, w, o);
                }
            })?,
        }
        Tensor::from_vec(out, (b, 3, oh, ow), z.device())
    }

    /// # Shapes
    /// (b, C, S/2^L, S/2^L) -> (b, 3, S, S) in [0, 1].
    pub fn forward(&self, z: &Tensor) -> Result<Tensor> {
        self.forward_over(z, None)
    }
}

/// E and D with the latent scaling.
#[derive(Debug, Clone)]
pub struct Vae {
    pub encoder: Encoder,
    pub decoder: Decoder,
    pub cfg: VaeConfig,
}

impl Vae {
    pub const KIND: &'static str = "vae";

    pub fn new(cfg: &VaeConfig, vb: &Vars) -> EgoResult<Self> {
        cfg.validate()?;
        Ok(Vae { encoder: Encoder::new(cfg, &vb.pp("encoder"))?, decoder: Decoder::new(cfg, &vb.pp("decoder"))?, cfg: cfg.clone() })
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> EgoResult<Self> {
        let wf = WeightFile::parse(bytes, name, Self::KIND)?;
        let cfg: VaeConfig = wf.config(name)?;
        Vae::new(&cfg, &wf.vars()?)
    }

    /// Scaled latent means.
    pub fn encode(&self, x: &Tensor) -> EgoResult<Tensor> {
        Ok((self.encoder.forward(x)?.0 * self.cfg.scaling_factor)?)
    }

    /// Images from scaled latents.
    pub fn decode(&self, z: &Tensor) -> EgoResult<Tensor> {
        self.decode_over(z, None)
    }

    /// Images from scaled latents, composited by a composite decoder over
    /// `last`: the frame before ((b, 3, S, S) in [0, 1]) and its scaled
    /// latents (b, C, S/2^L, S/2^L); other decoders ignore it.
    pub fn decode_over(&self, z: &Tensor, last: Option<(&Tensor, &Tensor)>) -> EgoResult<Tensor> {
        let sf = self.cfg.scaling_factor;
        let Some((image, z_last)) = last else {
            return Ok(self.decoder.forward(&(z / sf)?)?);
        };
        let (b, _, _, _) = z.dims4()?;
        let want = [b, 3, self.cfg.image_size, self.cfg.image_size];
        if image.dims() != want || z_last.dims() != z.dims() {
            return Err(Error::Invalid(format!(
                "decode_over: the last frame is {:?} and its latents {:?} for latents {:?}; expected {want:?} and the latents' shape",
                image.dims(),
                z_last.dims(),
                z.dims()
            )));
        }
        Ok(self.decoder.forward_over(&(z / sf)?, Some((image, &(z_last / sf)?)))?)
    }
}
