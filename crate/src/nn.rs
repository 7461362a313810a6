//! Transformer building blocks shared by the encoders and the autoregressive
//! model (mirror: `train/nn.py`, same names and math).
//!
//! Pre-LayerNorm blocks: `x + attn(ln1(x))`, then `x + mlp(ln2(x))`, with a
//! SiLU MLP and LayerNorm eps 1e-5.

use std::sync::Arc;

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{layer_norm, linear, LayerNorm, Linear, VarBuilder};

/// LayerNorm epsilon on both sides.
pub const LN_EPS: f64 = 1e-5;

/// Multi-head self-attention (`qkv`, `out`).
#[derive(Debug, Clone)]
pub struct Attention {
    qkv: Linear,
    out: Linear,
    heads: usize,
}

impl Attention {
    pub fn new(width: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || width % heads != 0 {
            candle_core::bail!("width {width} is not divisible by {heads} heads");
        }
        Ok(Attention { qkv: linear(width, 3 * width, vb.pp("qkv"))?, out: linear(width, width, vb.pp("out"))?, heads })
    }

    /// `qkv`, `out`.
    pub fn parts(&self) -> (&Linear, &Linear) {
        (&self.qkv, &self.out)
    }

    /// # Shapes
    /// `x`: (b, t, c) -> (b, t, c). With `causal`, position i sees 0..=i.
    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        let (b, t, c) = x.dims3()?;
        let (h, d) = (self.heads, c / self.heads);
        let qkv = self.qkv.forward(x)?.reshape((b, t, 3, h, d))?.permute((2, 0, 3, 1, 4))?; // (3, b, h, t, d)
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let mut att = (q.matmul(&k.t()?.contiguous()?)? / (d as f64).sqrt())?; // (b, h, t, t)
        if causal {
            att = att.broadcast_add(&causal_mask(t, x.device())?)?;
        }
        let y = candle_nn::ops::softmax_last_dim(&att)?.matmul(&v)?; // (b, h, t, d)
        self.out.forward(&y.transpose(1, 2)?.reshape((b, t, c))?)
    }
}

/// (t, t) additive mask: 0 on and below the diagonal, -inf above.
pub fn causal_mask(t: usize, device: &Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..t * t).map(|k| if k % t > k / t { f32::NEG_INFINITY } else { 0.0 }).collect();
    Tensor::from_vec(v, (t, t), device)
}

/// Two linear layers with SiLU between them (`fc1`, `fc2`).
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(width: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Mlp { fc1: linear(width, hidden, vb.pp("fc1"))?, fc2: linear(hidden, width, vb.pp("fc2"))? })
    }
}

impl Mlp {
    /// `fc1`, `fc2`.
    pub fn parts(&self) -> (&Linear, &Linear) {
        (&self.fc1, &self.fc2)
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.silu()?)
    }
}

/// One pre-LN transformer block (`ln1`, `attn`, `ln2`, `mlp`). It runs in
/// the plain loops of [`crate::fast`] (its weights packed once here); candle's
/// ops are [`Block::forward_reference`], which the tests compare it with.
#[derive(Debug, Clone)]
pub struct Block {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    mlp: Mlp,
    fast: Arc<crate::fast::Layer>,
}

impl Block {
    pub fn new(width: usize, heads: usize, mlp_ratio: usize, vb: VarBuilder) -> Result<Self> {
        let (ln1, attn) = (layer_norm(width, LN_EPS, vb.pp("ln1"))?, Attention::new(width, heads, vb.pp("attn"))?);
        let (ln2, mlp) = (layer_norm(width, LN_EPS, vb.pp("ln2"))?, Mlp::new(width, mlp_ratio * width, vb.pp("mlp"))?);
        let fast = Arc::new(crate::fast::Layer::new((&ln1, &attn.qkv, &attn.out, &ln2, &mlp.fc1, &mlp.fc2), heads)?);
        Ok(Block { ln1, attn, ln2, mlp, fast })
    }

    /// # Shapes
    /// `x`: (b, t, c) f32 -> (b, t, c). With `causal`, position i sees 0..=i.
    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        if x.dtype() != DType::F32 {
            return self.forward_reference(x, causal);
        }
        crate::fast::forward_tensor(&[&self.fast], x, causal)
    }

    /// [`Block::forward`] in candle's ops (any dtype).
    pub fn forward_reference(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.ln1.forward(x)?, causal)?)?;
        &x + self.mlp.forward(&self.ln2.forward(&x)?)?
    }

    /// The block's packed weights, for [`crate::decode::TokenDecoder`].
    pub fn fast(&self) -> &Arc<crate::fast::Layer> {
        &self.fast
    }
}

/// `n` blocks applied in order, named `blocks.{i}` under the caller's path
/// (`nn.ModuleList` named `blocks` on the Python side).
#[derive(Debug, Clone)]
pub struct Blocks(Vec<Block>);

impl Blocks {
    pub fn new(n: usize, width: usize, heads: usize, mlp_ratio: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("blocks");
        (0..n).map(|i| Block::new(width, heads, mlp_ratio, vb.pp(i))).collect::<Result<_>>().map(Blocks)
    }

    /// # Shapes
    /// `x`: (b, t, c) -> (b, t, c).
    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        if x.dtype() != DType::F32 || self.0.is_empty() {
            return self.forward_reference(x, causal);
        }
        crate::fast::forward_tensor(&self.0.iter().map(|b| b.fast.as_ref()).collect::<Vec<_>>(), x, causal)
    }

    /// [`Blocks::forward`] in candle's ops.
    pub fn forward_reference(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        self.0.iter().try_fold(x.clone(), |x, blk| blk.forward_reference(&x, causal))
    }

    /// The blocks, in order.
    pub fn blocks(&self) -> &[Block] {
        &self.0
    }
}

/// L2-normalizes the last dimension.
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.clamp(1e-12, f64::MAX)?;
    x.broadcast_div(&n)
}

/// Loads safetensors bytes as a VarBuilder on the CPU in f32.
pub fn var_builder(bytes: &[u8]) -> Result<VarBuilder<'static>> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
    Ok(VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu))
}

/// A 3x3 convolution with padding 1, the UNet's and the VAE's, stride 1
/// or 2, as [`crate::fast::conv3`]: one packed matrix product of the
/// weights (cout, cin·9) with the input packed in im2col order, which
/// measured faster than candle's convolution (which builds the im2col matrix
/// element by element) and than a candle matmul over a row-copied one
/// (docs/RESULTS.md), with the SiLU before it, a 2x upsampling, an extra
/// bias and a residual fused where asked ([`Conv3::forward_fused`]). The
/// same weights as candle's `Conv2d` (`weight`, `bias`), and the same result
/// to float rounding (`crate/tests/conv.rs`).
#[derive(Debug, Clone)]
pub struct Conv3 {
    conv: candle_nn::Conv2d,
    stride: usize,
    /// (cout, cin·9) row-major and (cout), for strides 1 and 2.
    fast: Option<(Vec<f32>, Vec<f32>)>,
}

/// What [`Conv3::forward_fused`] does around the convolution: SiLU on its
/// input, an extra bias a channel (`(n, cout)`), a residual added to its
/// output (`(n, cout, oh, ow)`).
#[derive(Debug, Clone, Copy, Default)]
pub struct Fuse<'a> {
    pub silu: bool,
    pub extra_bias: Option<&'a Tensor>,
    pub residual: Option<&'a Tensor>,
}

impl Conv3 {
    pub fn new(cin: usize, cout: usize, stride: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let cfg = candle_nn::Conv2dConfig { padding: 1, stride, ..Default::default() };
        let conv = candle_nn::conv2d(cin, cout, 3, cfg, vb)?;
        let fast = if stride <= 2 {
            let b = match conv.bias() {
                Some(b) => b.to_dtype(DType::F32)?.to_vec1::<f32>()?,
                None => vec![0.0; cout],
            };
            Some((conv.weight().to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?, b))
        } else {
            None
        };
        Ok(Conv3 { conv, stride, fast })
    }

    /// candle's convolution, the reference the fast path is tested against.
    pub fn reference(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.conv.forward(x)
    }

    /// The convolution of `x` upsampled 2x (nearest) first, without the
    /// upsampled tensor: (n, cin, h, w) -> (n, cout, 2h, 2w).
    pub fn forward_upsampled(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_fused(x, true, Fuse::default())
    }

    /// `conv(up?(silu?(x))) + extra_bias + residual` in one pass over the
    /// image (see [`Fuse`]); candle's ops where the fast path does not apply
    /// (another dtype, an upsampling with stride 2), with the same result to
    /// float rounding (`crate/tests/conv.rs`).
    pub fn forward_fused(&self, x: &Tensor, upsample: bool, f: Fuse) -> candle_core::Result<Tensor> {
        let (n, cin, h, wd) = x.dims4()?;
        let sample = match (upsample, self.stride) {
            (false, 1) => crate::fast::Sample::Same,
            (true, 1) => crate::fast::Sample::Up,
            _ => crate::fast::Sample::Down,
        };
        let (oh, ow) = sample.out_size(h, wd);
        let fast = match &self.fast {
            Some((w, b)) if cin * 9 * b.len() == w.len() && x.dtype() == DType::F32 && h > 0 && wd > 0
                && !(upsample && self.stride != 1) => Some((w, b)),
            _ => None,
        };
        let Some((w, b)) = fast else {
            let x = if f.silu { x.silu()? } else { x.clone() };
            let x = if upsample { x.upsample_nearest2d(2 * h, 2 * wd)? } else { x };
            let mut y = self.conv.forward(&x)?;
            if let Some(e) = f.extra_bias {
                y = y.broadcast_add(&e.unsqueeze(2)?.unsqueeze(3)?)?;
            }
            return match f.residual {
                Some(r) => y + r,
                None => Ok(y),
            };
        };
        let cout = b.len();
        if f.extra_bias.is_some_and(|e| e.dims() != [n, cout]) {
            candle_core::bail!("an extra bias of {:?} for {n} images of {cout} channels", f.extra_bias.map(|e| e.dims()));
        }
        let extra = f.extra_bias.map(|e| e.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()).transpose()?;
        let mut out = match f.residual {
            Some(r) if r.dims() == [n, cout, oh, ow] => r.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?,
            Some(r) => candle_core::bail!("a residual of {:?} for an output of {:?}", r.dims(), [n, cout, oh, ow]),
            None => vec![0f32; n * cout * oh * ow],
        };
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let mut s = crate::fast::ConvScratch::default();
        for (i, (img, o)) in xv.chunks_exact(cin * h * wd).zip(out.chunks_exact_mut(cout * oh * ow)).enumerate() {
            let c = crate::fast::Conv3In {
                x: img,
                cin,
                h,
                w: wd,
                sample,
                silu: f.silu,
                extra_bias: extra.as_ref().map(|e| &e[i * cout..][..cout]),
                add: f.residual.is_some(),
            };
            crate::fast::conv3(c, w, b, o, &mut s);
        }
        Tensor::from_vec(out, (n, cout, oh, ow), x.device())
    }
}

impl Module for Conv3 {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_fused(x, false, Fuse::default())
    }
}
