//! Stage I vision encoder Φ_V and text encoder ψ: the small CLIP trained here
//! (paper, Method, "Vision Encoder"; the paper freezes a pretrained CLIP).
//! Mirror: `train/model/clip.py`; the module tree is the weight names.
//!
//! - [`VisionEncoder`]: 64x64 RGB in [0, 1] -> 8x8 patches -> linear patch
//!   embedding, a class token and learned positions -> pre-LN transformer ->
//!   `ln_post`. Its tokens feed Stage I's projection F; the class token
//!   through `proj` is the image embedding.
//! - [`TextEncoder`]: `[BOS] text [EOS] [PAD]…` -> causal transformer ->
//!   `ln_final`; the feature at `[EOS]` through `proj` is ψ(T).
//! - [`Clip::score`]: cosine similarity of the two, our CLIP-score.

use candle_core::{Device, IndexOp, Module, Tensor};
use candle_nn::{Embedding, LayerNorm};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::model::layers::{embedding, l2_normalize, layer_norm_module, linear, linear_no_bias, Blocks, Linear, Vars};
use crate::io::weights::WeightFile;

/// The CLIP's configuration; the same JSON schema as `train/model/clip.py`'s `ClipConfig`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipConfig {
    /// Frame edge in pixels.
    pub image_size: usize,
    /// Patch edge; `image_size` must be a multiple.
    pub patch_size: usize,
    /// Vision transformer width, depth and heads.
    pub vision_width: usize,
    pub vision_layers: usize,
    pub vision_heads: usize,
    /// Text transformer width, depth and heads.
    pub text_width: usize,
    pub text_layers: usize,
    pub text_heads: usize,
    /// Longest id sequence, `[BOS]` and `[EOS]` included.
    pub max_text_len: usize,
    /// The tokenizer's vocabulary size.
    pub vocab_size: usize,
    /// Width of the joint image-text space.
    pub embed_dim: usize,
    /// MLP hidden width as a multiple of the block width.
    pub mlp_ratio: usize,
    /// Special ids of the tokenizer.
    pub bos_id: u32,
    pub eos_id: u32,
    pub pad_id: u32,
}

impl ClipConfig {
    /// Checks the sizes fit together.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(format!("clip config: {m}")));
        let sizes = [
            self.image_size, self.patch_size, self.vision_width, self.vision_layers, self.vision_heads, self.text_width,
            self.text_layers, self.text_heads, self.max_text_len, self.vocab_size, self.embed_dim, self.mlp_ratio,
        ];
        if sizes.iter().any(|&v| v == 0 || v > 1 << 16) {
            return bad(format!("sizes must be in 1..=65536: {sizes:?}"));
        }
        if self.patch_size == 0 || self.image_size % self.patch_size != 0 {
            return bad(format!("image_size {} is not a multiple of patch_size {}", self.image_size, self.patch_size));
        }
        for (w, h, what) in [(self.vision_width, self.vision_heads, "vision"), (self.text_width, self.text_heads, "text")] {
            if h == 0 || w % h != 0 {
                return bad(format!("{what} width {w} is not divisible by {h} heads"));
            }
        }
        if self.max_text_len < 3 {
            return bad("max_text_len must leave room for [BOS], a token and [EOS]".into());
        }
        Ok(())
    }

    /// Patches per frame.
    pub fn n_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// (b, 3, H, W) -> (b, (H/p)(W/p), 3·p·p), patches in row-major order.
pub fn patchify(images: &Tensor, p: usize) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = images.dims4()?;
    images
        .reshape((b, c, h / p, p, w / p, p))?
        .permute((0, 2, 4, 1, 3, 5))? // (b, gh, gw, c, p, p)
        .reshape((b, (h / p) * (w / p), c * p * p))
}

/// Φ_V.
#[derive(Debug, Clone)]
pub struct VisionEncoder {
    patch_embed: Linear,
    cls: Tensor,
    pos_embed: Tensor,
    blocks: Blocks,
    ln_post: LayerNorm,
    proj: Linear,
    cfg: ClipConfig,
}

impl VisionEncoder {
    pub fn new(cfg: &ClipConfig, vb: &Vars) -> candle_core::Result<Self> {
        let w = cfg.vision_width;
        Ok(VisionEncoder {
            patch_embed: linear(3 * cfg.patch_size * cfg.patch_size, w, &vb.pp("patch_embed"))?,
            cls: vb.get(w, "cls")?,
            pos_embed: vb.get((cfg.n_patches() + 1, w), "pos_embed")?,
            blocks: Blocks::new(cfg.vision_layers, w, cfg.vision_heads, cfg.mlp_ratio, vb)?,
            ln_post: layer_norm_module(w, &vb.pp("ln_post"))?,
            proj: linear_no_bias(w, cfg.embed_dim, &vb.pp("proj"))?,
            cfg: cfg.clone(),
        })
    }

    /// # Shapes
    /// `images`: (b, 3, S, S) in [0, 1] -> (b, 1 + patches, vision_width); token 0 is the class token.
    pub fn tokens(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.patch_embed.forward(&patchify(&images.affine(2.0, -1.0)?, self.cfg.patch_size)?)?; // (b, n, w)
        let b = x.dim(0)?;
        let cls = self.cls.reshape((1, 1, self.cfg.vision_width))?.repeat((b, 1, 1))?;
        let x = Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.pos_embed)?;
        self.ln_post.forward(&self.blocks.forward(&x, false)?)
    }

    /// # Shapes
    /// `images`: (b, 3, S, S) in [0, 1] -> (b, embed_dim), not normalized.
    pub fn forward(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        self.proj.forward(&self.tokens(images)?.i((.., 0))?)
    }
}

/// ψ.
#[derive(Debug, Clone)]
pub struct TextEncoder {
    token_embed: Embedding,
    pos_embed: Tensor,
    blocks: Blocks,
    ln_final: LayerNorm,
    proj: Linear,
    cfg: ClipConfig,
}

impl TextEncoder {
    pub fn new(cfg: &ClipConfig, vb: &Vars) -> candle_core::Result<Self> {
        let w = cfg.text_width;
        Ok(TextEncoder {
            token_embed: embedding(cfg.vocab_size, w, &vb.pp("token_embed"))?,
            pos_embed: vb.get((cfg.max_text_len, w), "pos_embed")?,
            blocks: Blocks::new(cfg.text_layers, w, cfg.text_heads, cfg.mlp_ratio, vb)?,
            ln_final: layer_norm_module(w, &vb.pp("ln_final"))?,
            proj: linear_no_bias(w, cfg.embed_dim, &vb.pp("proj"))?,
            cfg: cfg.clone(),
        })
    }

    /// # Shapes
    /// `ids`: (b, t) u32 -> (b, t, text_width), causal.
    pub fn tokens(&self, ids: &Tensor) -> candle_core::Result<Tensor> {
        let t = ids.dim(1)?;
        let x = self.token_embed.forward(ids)?.broadcast_add(&self.pos_embed.narrow(0, 0, t)?)?;
        self.ln_final.forward(&self.blocks.forward(&x, true)?)
    }

    /// # Shapes
    /// `ids`: (b, t) u32, one `[EOS]` a row -> (b, embed_dim) at the `[EOS]`.
    pub fn forward(&self, ids: &Tensor) -> candle_core::Result<Tensor> {
        let rows = ids.to_vec2::<u32>()?;
        let eos: Vec<u32> = rows
            .iter()
            .map(|r| r.iter().position(|&i| i == self.cfg.eos_id).unwrap_or(0) as u32)
            .collect();
        let (b, t) = ids.dims2()?;
        let x = self.tokens(ids)?; // (b, t, w)
        let flat = x.reshape((b * t, self.cfg.text_width))?;
        let idx: Vec<u32> = eos.iter().enumerate().map(|(r, &e)| r as u32 * t as u32 + e).collect();
        let at = flat.index_select(&Tensor::new(idx, ids.device())?, 0)?; // (b, w)
        self.proj.forward(&at)
    }
}

/// Φ_V and ψ with the learned temperature.
#[derive(Debug, Clone)]
pub struct Clip {
    pub vision: VisionEncoder,
    pub text: TextEncoder,
    pub logit_scale: Tensor,
    pub cfg: ClipConfig,
}

impl Clip {
    /// Weight-file kind written by `train/model/clip.py`'s export.
    pub const KIND: &'static str = "clip";

    pub fn new(cfg: &ClipConfig, vb: &Vars) -> Result<Self> {
        cfg.validate()?;
        Ok(Clip {
            vision: VisionEncoder::new(cfg, &vb.pp("vision"))?,
            text: TextEncoder::new(cfg, &vb.pp("text"))?,
            logit_scale: vb.get(1, "logit_scale")?,
            cfg: cfg.clone(),
        })
    }

    /// Loads a CLIP weight file from its bytes (config and checksum checked).
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        let wf = WeightFile::parse(bytes, name, Self::KIND)?;
        let cfg: ClipConfig = wf.config(name)?;
        Clip::new(&cfg, &wf.vars()?)
    }

    /// Checks that `tok` is the tokenizer these weights were trained with.
    pub fn check_tokenizer(&self, tok: &crate::model::tokenizer::TextTokenizer) -> Result<()> {
        let (c, s) = (&self.cfg, tok.special());
        if tok.vocab_size() != c.vocab_size || (s.bos, s.eos, s.pad) != (c.bos_id, c.eos_id, c.pad_id) {
            return Err(Error::Invalid(format!(
                "the tokenizer ({} ids, bos/eos/pad {}/{}/{}) is not the one this CLIP was trained with ({} ids, {}/{}/{})",
                tok.vocab_size(), s.bos, s.eos, s.pad, c.vocab_size, c.bos_id, c.eos_id, c.pad_id
            )));
        }
        Ok(())
    }

    /// Text ids for `texts`: `[BOS] ids [EOS] [PAD]…`, cut to `max_text_len`.
    pub fn text_ids(&self, tok: &crate::model::tokenizer::TextTokenizer, texts: &[&str]) -> Result<Tensor> {
        self.check_tokenizer(tok)?;
        let c = &self.cfg;
        let mut rows = Vec::with_capacity(texts.len() * c.max_text_len);
        for t in texts {
            let mut ids = tok.encode(t)?;
            ids.truncate(c.max_text_len - 2);
            rows.push(c.bos_id);
            rows.extend(&ids);
            rows.push(c.eos_id);
            rows.extend(std::iter::repeat_n(c.pad_id, c.max_text_len - ids.len() - 2));
        }
        Ok(Tensor::from_vec(rows, (texts.len(), c.max_text_len), &Device::Cpu)?)
    }

    /// # Shapes
    /// `images`: (b_i, 3, S, S) in [0, 1], `ids`: (b_t, t) -> (b_i, b_t) cosine similarities.
    pub fn score(&self, images: &Tensor, ids: &Tensor) -> Result<Tensor> {
        let a = l2_normalize(&self.vision.forward(images)?)?;
        let b = l2_normalize(&self.text.forward(ids)?)?;
        Ok(a.matmul(&b.t()?)?)
    }
}

/// (size, size, 3) u8 frames -> (b, 3, size, size) f32 in [0, 1].
pub fn frames_to_tensor(frames: &[&[u8]], size: usize) -> Result<Tensor> {
    let n = size * size * 3;
    let mut data = Vec::with_capacity(frames.len() * n);
    for (k, f) in frames.iter().enumerate() {
        if f.len() != n {
            return Err(Error::Invalid(format!("frame {k} has {} bytes, expected {size}x{size}x3 = {n}", f.len())));
        }
        data.extend(f.iter().map(|&v| v as f32 / 255.0));
    }
    Ok(Tensor::from_vec(data, (frames.len(), size, size, 3), &Device::Cpu)?.permute((0, 3, 1, 2))?.contiguous()?)
}
