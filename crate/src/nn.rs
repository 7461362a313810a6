//! Transformer building blocks shared by the encoders and the autoregressive
//! model (mirror: `train/nn.py`, same names and math).
//!
//! Pre-LayerNorm blocks: `x + attn(ln1(x))`, then `x + mlp(ln2(x))`, with a
//! SiLU MLP and LayerNorm eps 1e-5.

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

    /// Causal attention of `t` new positions over the cached ones and
    /// themselves; appends their keys and values to `cache`. Equal to
    /// [`Attention::forward`] with `causal` over the whole sequence.
    ///
    /// # Shapes
    /// `x`: (b, t, c) -> (b, t, c).
    pub fn forward_cached(&self, x: &Tensor, cache: &mut KvCache) -> Result<Tensor> {
        let (b, t, c) = x.dims3()?;
        let (h, d) = (self.heads, c / self.heads);
        let qkv = self.qkv.forward(x)?.reshape((b, t, 3, h, d))?.permute((2, 0, 3, 1, 4))?;
        let q = qkv.get(0)?.contiguous()?;
        let (mut k, mut v) = (qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
        let past = cache.len();
        if let Some((pk, pv)) = &cache.kv {
            k = Tensor::cat(&[pk, &k], 2)?;
            v = Tensor::cat(&[pv, &v], 2)?;
        }
        let mut att = (q.matmul(&k.t()?.contiguous()?)? / (d as f64).sqrt())?; // (b, h, t, past + t)
        if t > 1 {
            att = att.broadcast_add(&causal_mask_after(t, past, x.device())?)?;
        }
        let y = candle_nn::ops::softmax_last_dim(&att)?.matmul(&v)?;
        cache.kv = Some((k, v));
        self.out.forward(&y.transpose(1, 2)?.reshape((b, t, c))?)
    }
}

/// (t, t) additive mask: 0 on and below the diagonal, -inf above.
pub fn causal_mask(t: usize, device: &Device) -> Result<Tensor> {
    causal_mask_after(t, 0, device)
}

/// (t, past + t) additive mask for `t` new positions after `past` cached
/// ones: new position i sees 0..=past + i.
pub fn causal_mask_after(t: usize, past: usize, device: &Device) -> Result<Tensor> {
    let n = past + t;
    let v: Vec<f32> = (0..t * n).map(|k| if k % n > past + k / n { f32::NEG_INFINITY } else { 0.0 }).collect();
    Tensor::from_vec(v, (t, n), device)
}

/// Keys and values of the positions seen so far, for incremental causal
/// decoding (one per attention layer).
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    kv: Option<(Tensor, Tensor)>,
}

impl KvCache {
    /// Positions held.
    pub fn len(&self) -> usize {
        self.kv.as_ref().map_or(0, |(k, _)| k.dim(2).unwrap_or(0))
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The keys and values held, each (b, heads, positions, head_dim).
    pub fn tensors(&self) -> Option<(&Tensor, &Tensor)> {
        self.kv.as_ref().map(|(k, v)| (k, v))
    }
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

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.silu()?)
    }
}

/// One pre-LN transformer block (`ln1`, `attn`, `ln2`, `mlp`).
#[derive(Debug, Clone)]
pub struct Block {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    pub fn new(width: usize, heads: usize, mlp_ratio: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Block {
            ln1: layer_norm(width, LN_EPS, vb.pp("ln1"))?,
            attn: Attention::new(width, heads, vb.pp("attn"))?,
            ln2: layer_norm(width, LN_EPS, vb.pp("ln2"))?,
            mlp: Mlp::new(width, mlp_ratio * width, vb.pp("mlp"))?,
        })
    }

    /// # Shapes
    /// `x`: (b, t, c) -> (b, t, c).
    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        let x = (x + self.attn.forward(&self.ln1.forward(x)?, causal)?)?;
        &x + self.mlp.forward(&self.ln2.forward(&x)?)?
    }

    /// Its layers (`ln1`, `attn.qkv`, `attn.out`, `ln2`, `mlp.fc1`, `mlp.fc2`),
    /// for [`crate::decode::TokenDecoder`].
    pub fn parts(&self) -> (&LayerNorm, &Linear, &Linear, &LayerNorm, &Linear, &Linear) {
        (&self.ln1, &self.attn.qkv, &self.attn.out, &self.ln2, &self.mlp.fc1, &self.mlp.fc2)
    }

    /// [`Block::forward`], causal, with a key/value cache.
    pub fn forward_cached(&self, x: &Tensor, cache: &mut KvCache) -> Result<Tensor> {
        let x = (x + self.attn.forward_cached(&self.ln1.forward(x)?, cache)?)?;
        &x + self.mlp.forward(&self.ln2.forward(&x)?)?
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
        self.0.iter().try_fold(x.clone(), |x, blk| blk.forward(&x, causal))
    }

    /// Causal forward of new positions with one cache per block (`caches`
    /// starts empty, see [`Blocks::new_caches`]).
    pub fn forward_cached(&self, x: &Tensor, caches: &mut [KvCache]) -> Result<Tensor> {
        if caches.len() != self.0.len() {
            candle_core::bail!("{} caches for {} blocks", caches.len(), self.0.len());
        }
        self.0.iter().zip(caches.iter_mut()).try_fold(x.clone(), |x, (blk, c)| blk.forward_cached(&x, c))
    }

    /// The blocks, in order.
    pub fn blocks(&self) -> &[Block] {
        &self.0
    }

    /// Empty caches, one per block.
    pub fn new_caches(&self) -> Vec<KvCache> {
        vec![KvCache::default(); self.0.len()]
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

/// A 3x3 convolution with padding 1, the UNet's and the VAE's. Stride 1
/// (all but the encoder's downsamplings) runs as one matmul of the weights
/// (cout, cin·9) with an im2col matrix built from whole-row copies; candle's
/// own conv builds that matrix element by element, which measured 2–4x
/// slower at these sizes (docs/RESULTS.md, "The shipped student"). Stride 2
/// is candle's conv. The same weights either way (`weight`, `bias`), and the
/// same result to float rounding (`crate/tests/conv.rs`).
#[derive(Debug, Clone)]
pub struct Conv3 {
    conv: candle_nn::Conv2d,
    /// (cout, cin·9) and (cout, 1), for stride 1.
    fast: Option<(Tensor, Tensor)>,
}

impl Conv3 {
    pub fn new(cin: usize, cout: usize, stride: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let cfg = candle_nn::Conv2dConfig { padding: 1, stride, ..Default::default() };
        let conv = candle_nn::conv2d(cin, cout, 3, cfg, vb)?;
        let fast = if stride == 1 {
            let b = conv.bias().cloned().unwrap_or(Tensor::zeros(cout, conv.weight().dtype(), conv.weight().device())?);
            Some((conv.weight().reshape((cout, cin * 9))?.contiguous()?, b.reshape((cout, 1))?))
        } else {
            None
        };
        Ok(Conv3 { conv, fast })
    }

    /// candle's convolution, the reference the fast path is tested against.
    pub fn reference(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.conv.forward(x)
    }
}

impl Module for Conv3 {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let Some((w, b)) = &self.fast else { return self.conv.forward(x) };
        let (n, cin, h, wd) = x.dims4()?;
        if cin * 9 != w.dim(1)? || x.dtype() != DType::F32 || h == 0 || wd == 0 {
            return self.conv.forward(x);
        }
        let hw = h * wd;
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let mut outs = Vec::with_capacity(n);
        for img in xv.chunks_exact(cin * hw) {
            let mut col = vec![0f32; cin * 9 * hw];
            for ci in 0..cin {
                let plane = &img[ci * hw..][..hw];
                for k in 0..9 {
                    let (ky, kx) = (k / 3, k % 3);
                    let row = &mut col[(ci * 9 + k) * hw..][..hw];
                    for y in 0..h {
                        let sy = y + ky;
                        if sy == 0 || sy > h {
                            continue; // the zero padding above and below
                        }
                        let src = &plane[(sy - 1) * wd..][..wd];
                        let dst = &mut row[y * wd..][..wd];
                        match kx {
                            0 => dst[1..].copy_from_slice(&src[..wd - 1]),
                            1 => dst.copy_from_slice(src),
                            _ => dst[..wd - 1].copy_from_slice(&src[1..]),
                        }
                    }
                }
            }
            let col = Tensor::from_vec(col, (cin * 9, hw), x.device())?;
            outs.push(w.matmul(&col)?.broadcast_add(b)?);
        }
        Tensor::stack(&outs, 0)?.reshape((n, w.dim(0)?, h, wd))
    }
}
