//! The layers every model is built of, each with one `forward` over the
//! kernels of [`crate::kernels`] (mirror: `train/model/layers.py`, same
//! names and math): the dense layer, LayerNorm, the pre-LN transformer
//! block, the 3x3 and 1x1 convolutions and GroupNorm with its SiLU. Their
//! weights are read once at load into the layouts the kernels take (a
//! quantized file's Q8_0 blocks kept as int8 for one-row products);
//! `crate/tests/layers.rs` compares every forward with candle's ops.
//!
//! Pre-LN blocks: `x + attn(ln1(x))`, then `x + mlp(ln2(x))`, with a SiLU
//! MLP and LayerNorm eps 1e-5.

use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::kernels::attention::{attend, attend_cached, Rows};
use crate::kernels::q8::{self, QPanels};
use crate::kernels::{conv1, conv3, gemm, group_norm, layer_norm, silu, Conv3In, ConvWeights, Packed, Sample};

/// LayerNorm epsilon on both sides.
pub const LN_EPS: f64 = 1e-5;
/// GroupNorm epsilon on both sides.
pub const GN_EPS: f64 = 1e-5;

/// The weights a model is built from: candle's [`VarBuilder`] (every tensor
/// as f32, by module path) and, for a quantized file, the Q8_0 blocks of
/// each tensor stored so, as the file holds them.
#[derive(Clone)]
pub struct Vars {
    vb: VarBuilder<'static>,
    q8: Arc<HashMap<String, Arc<Vec<u8>>>>,
}

impl From<VarBuilder<'static>> for Vars {
    fn from(vb: VarBuilder<'static>) -> Self {
        Vars { vb, q8: Arc::default() }
    }
}

impl Vars {
    /// `q8`: tensor name -> its Q8_0 blocks.
    pub fn new(vb: VarBuilder<'static>, q8: HashMap<String, Vec<u8>>) -> Self {
        Vars { vb, q8: Arc::new(q8.into_iter().map(|(k, v)| (k, Arc::new(v))).collect()) }
    }

    /// The weights under `name` (`{prefix}.{name}`).
    pub fn pp(&self, name: impl ToString) -> Vars {
        Vars { vb: self.vb.pp(name), q8: self.q8.clone() }
    }

    /// The tensor `name` under this prefix, checked to be `shape`.
    pub fn get<S: Into<candle_core::Shape>>(&self, shape: S, name: &str) -> Result<Tensor> {
        self.vb.get(shape, name)
    }

    /// candle's builder at this prefix, for candle_nn's layers.
    pub fn vb(&self) -> VarBuilder<'static> {
        self.vb.clone()
    }

    /// The Q8_0 blocks of tensor `name` under this prefix, where the file
    /// stores it so (shared, not copied: a layer that keeps them holds the
    /// file's one copy).
    pub fn q8_blocks(&self, name: &str) -> Option<Arc<Vec<u8>>> {
        let prefix = self.vb.prefix();
        let full = if prefix.is_empty() { name.to_string() } else { format!("{prefix}.{name}") };
        self.q8.get(&full).cloned()
    }
}

/// Loads safetensors bytes (f32) as [`Vars`] on the CPU.
pub fn vars(bytes: &[u8]) -> Result<Vars> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)?;
    Ok(VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu).into())
}

fn f32s(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
}

/// `f` on a tensor's values in row-major order: borrowed where the tensor
/// is a contiguous f32 one on the CPU (a layer's input, always), else copied.
pub(crate) fn with_f32s<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)), Some((a, b))) =
            (&*storage, layout.contiguous_offsets())
        {
            return Ok(f(&v[a..b]));
        }
    }
    Ok(f(&f32s(t)?))
}

/// `y = x Wᵀ + b`: W (d_out, d_in) packed for [`gemm`]; where the file
/// stores W as Q8_0, its blocks are also laid out as int8 panels at the
/// first one-row product (a token of narration), which reads those instead
/// (so the layers that only see many rows cost neither memory nor load time).
#[derive(Debug, Clone)]
pub struct Dense {
    w: Packed,
    b: Option<Vec<f32>>,
    /// W's Q8_0 blocks as stored, until the int8 panels are built from them.
    blocks: Option<Arc<Vec<u8>>>,
    q: Arc<OnceLock<Option<QPanels>>>,
}

impl Dense {
    /// `weight` (d_out, d_in), `bias` (d_out); `q8_blocks`: W's Q8_0 blocks.
    pub fn new(weight: &Tensor, bias: Option<&Tensor>, q8_blocks: Option<&[u8]>) -> Result<Self> {
        Dense::shared(weight, bias, q8_blocks.map(|q| Arc::new(q.to_vec())))
    }

    /// [`Dense::new`] with the blocks shared (a weight file's, through [`Vars::q8_blocks`]).
    pub fn shared(weight: &Tensor, bias: Option<&Tensor>, q8_blocks: Option<Arc<Vec<u8>>>) -> Result<Self> {
        let (d_out, d_in) = weight.dims2()?;
        let w = f32s(weight)?;
        let b = bias.map(f32s).transpose()?;
        if b.as_ref().is_some_and(|b| b.len() != d_out) {
            candle_core::bail!("a dense layer of {d_out} outputs with a bias of {:?}", bias.map(|b| b.dims().to_vec()));
        }
        Ok(Dense {
            w: Packed::new(d_in, d_out, |kk, j| w[j * d_in + kk]),
            b,
            blocks: q8_blocks.filter(|_| QPanels::supported()),
            q: Arc::default(),
        })
    }

    /// `weight` and `bias` under `vb`.
    pub fn load(d_in: usize, d_out: usize, vb: &Vars) -> Result<Self> {
        Dense::shared(&vb.get((d_out, d_in), "weight")?, Some(&vb.get(d_out, "bias")?), vb.q8_blocks("weight"))
    }

    /// The int8 panels (`None`: W is not stored as Q8_0 in whole rows of
    /// blocks, or the CPU has no AVX2).
    fn q8(&self) -> Option<&QPanels> {
        let blocks = self.blocks.as_ref()?;
        self.q.get_or_init(|| QPanels::from_blocks(self.w.n(), self.w.k(), blocks)).as_ref()
    }

    /// Whether one-row products read the weights as Q8_0 blocks.
    pub fn is_q8(&self) -> bool {
        self.q8().is_some()
    }

    pub fn d_in(&self) -> usize {
        self.w.k()
    }

    pub fn d_out(&self) -> usize {
        self.w.n()
    }

    /// `m` rows of `x` (m, d_in) -> `out` (m, d_out), or added to it with `add`.
    pub fn forward(&self, x: &[f32], m: usize, out: &mut [f32], add: bool) {
        if let Some(q) = if m == 1 { self.q8() } else { None } {
            q8::gemv(x, q, self.b.as_deref(), out, add);
            return;
        }
        gemm(x, self.w.k(), m, &self.w, self.b.as_deref(), out, self.w.n(), add)
    }
}

/// LayerNorm over the last dimension (`weight`, `bias`).
#[derive(Debug, Clone)]
pub struct Norm {
    w: Vec<f32>,
    b: Vec<f32>,
}

impl Norm {
    pub fn load(width: usize, vb: &Vars) -> Result<Self> {
        Ok(Norm { w: f32s(&vb.get(width, "weight")?)?, b: f32s(&vb.get(width, "bias")?)? })
    }

    pub fn width(&self) -> usize {
        self.w.len()
    }

    /// Every row of `x` (rows of [`Norm::width`]) into `out`.
    pub fn forward(&self, x: &[f32], out: &mut Vec<f32>) {
        layer_norm(x, &self.w, &self.b, LN_EPS as f32, out)
    }
}

/// Scratch buffers of a block, kept between calls of one forward.
#[derive(Default)]
pub struct Scratch {
    h: Vec<f32>,
    qkv: Vec<f32>,
    kv: Vec<f32>,
    y: Vec<f32>,
    m: Vec<f32>,
    att: Vec<f32>,
    keys: Option<Packed>,
    values: Option<Packed>,
}

/// One pre-LN transformer block (`ln1`, `attn.qkv`, `attn.out`, `ln2`,
/// `mlp.fc1`, `mlp.fc2`), for whole sequences and one position at a time.
#[derive(Debug, Clone)]
pub struct Block {
    ln1: Norm,
    qkv: Dense,
    out: Dense,
    ln2: Norm,
    fc1: Dense,
    fc2: Dense,
    heads: usize,
}

impl Block {
    pub fn new(width: usize, heads: usize, mlp_ratio: usize, vb: &Vars) -> Result<Self> {
        Block::from_parts(Norm::load(width, &vb.pp("ln1"))?, &vb.pp("attn"), Norm::load(width, &vb.pp("ln2"))?,
                          &vb.pp("mlp"), mlp_ratio * width, heads)
    }

    /// The block from its norms and the paths of its attention (`qkv`,
    /// `out`) and MLP (`fc1`, `fc2`): the UNet's transformer block reads its
    /// `ln3` as the MLP's norm.
    fn from_parts(ln1: Norm, attn: &Vars, ln2: Norm, mlp: &Vars, hidden: usize, heads: usize) -> Result<Self> {
        let w = ln1.width();
        if heads == 0 || w % heads != 0 || ln2.width() != w {
            candle_core::bail!("width {w} is not divisible by {heads} heads");
        }
        Ok(Block {
            ln1,
            qkv: Dense::load(w, 3 * w, &attn.pp("qkv"))?,
            out: Dense::load(w, w, &attn.pp("out"))?,
            ln2,
            fc1: Dense::load(w, hidden, &mlp.pp("fc1"))?,
            fc2: Dense::load(hidden, w, &mlp.pp("fc2"))?,
            heads,
        })
    }

    pub fn width(&self) -> usize {
        self.qkv.d_in()
    }

    /// The block on `m` positions `x` (m, width), in place. With `causal`,
    /// position i sees 0..=i. `kv`: the keys and values of the positions are
    /// appended to it (position-major, `pos * width + head * head_dim + j`),
    /// for token-at-a-time decoding after the sequence.
    pub fn forward_seq(&self, x: &mut [f32], m: usize, causal: bool, s: &mut Scratch, kv: Option<&mut (Vec<f32>, Vec<f32>)>) {
        self.self_attention(x, m, causal, s, kv);
        self.feed_forward(x, m, s);
    }

    /// `x += out(Attn(ln1 x))` over `m` positions (see [`Block::forward_seq`]).
    fn self_attention(&self, x: &mut [f32], m: usize, causal: bool, s: &mut Scratch, kv: Option<&mut (Vec<f32>, Vec<f32>)>) {
        let w = self.width();
        let (h, d) = (self.heads, w / self.heads);
        self.ln1.forward(x, &mut s.h);
        s.qkv.resize(m * 3 * w, 0.0);
        self.qkv.forward(&s.h, m, &mut s.qkv, false);
        if let Some((ks, vs)) = kv {
            for row in s.qkv.chunks_exact(3 * w) {
                ks.extend_from_slice(&row[w..2 * w]);
                vs.extend_from_slice(&row[2 * w..]);
            }
        }
        s.y.clear();
        s.y.resize(m * w, 0.0);
        let q = Rows { data: &s.qkv, ld: 3 * w, off: 0 };
        let k = Rows { data: &s.qkv, ld: 3 * w, off: w };
        let v = Rows { data: &s.qkv, ld: 3 * w, off: 2 * w };
        attend(q, k, v, m, m, h, d, causal, &mut s.att, &mut s.keys, &mut s.values, &mut s.y);
        self.out.forward(&s.y, m, x, true);
    }

    /// `x += fc2(SiLU(fc1(ln2 x)))` over `m` positions.
    fn feed_forward(&self, x: &mut [f32], m: usize, s: &mut Scratch) {
        self.ln2.forward(x, &mut s.h);
        s.m.resize(m * self.fc1.d_out(), 0.0);
        self.fc1.forward(&s.h, m, &mut s.m, false);
        silu(&mut s.m);
        self.fc2.forward(&s.m, m, x, true);
    }

    /// One position `x` (width) after the cached ones in `kv`, in place;
    /// appends its key and value (causal decoding).
    pub fn forward_token(&self, x: &mut [f32], s: &mut Scratch, kv: &mut (Vec<f32>, Vec<f32>)) {
        let w = self.width();
        self.ln1.forward(x, &mut s.h);
        s.qkv.resize(3 * w, 0.0);
        self.qkv.forward(&s.h, 1, &mut s.qkv, false);
        let (ks, vs) = kv;
        ks.extend_from_slice(&s.qkv[w..2 * w]);
        vs.extend_from_slice(&s.qkv[2 * w..]);
        attend_cached(&s.qkv[..w], ks, vs, self.heads, w / self.heads, &mut s.att, &mut s.y);
        self.out.forward(&s.y, 1, x, true);
        self.feed_forward(x, 1, s);
    }

    /// # Shapes
    /// `x`: (b, t, c) -> (b, t, c). With `causal`, position i sees 0..=i.
    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        forward_blocks(std::slice::from_ref(self), x, causal)
    }
}

/// Blocks applied in order to every sequence of a (b, t, c) tensor.
fn forward_blocks(blocks: &[Block], x: &Tensor, causal: bool) -> Result<Tensor> {
    let (b, t, c) = x.dims3()?;
    if let Some(w) = blocks.iter().map(Block::width).find(|&w| w != c) {
        candle_core::bail!("blocks of width {w} given a width of {c}");
    }
    let mut v = f32s(x)?;
    let mut s = Scratch::default();
    for seq in v.chunks_exact_mut(t * c) {
        for blk in blocks {
            blk.forward_seq(seq, t, causal, &mut s, None);
        }
    }
    Tensor::from_vec(v, (b, t, c), x.device())
}

/// `n` blocks applied in order, named `blocks.{i}` under the caller's path
/// (`nn.ModuleList` named `blocks` on the Python side).
#[derive(Debug, Clone)]
pub struct Blocks(Arc<Vec<Block>>);

impl Blocks {
    pub fn new(n: usize, width: usize, heads: usize, mlp_ratio: usize, vb: &Vars) -> Result<Self> {
        let vb = vb.pp("blocks");
        (0..n).map(|i| Block::new(width, heads, mlp_ratio, &vb.pp(i))).collect::<Result<_>>().map(|b| Blocks(Arc::new(b)))
    }

    /// # Shapes
    /// `x`: (b, t, c) -> (b, t, c).
    pub fn forward(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        forward_blocks(&self.0, x, causal)
    }

    /// The blocks, in order.
    pub fn blocks(&self) -> &[Block] {
        &self.0
    }
}

/// The UNet's transformer block on one latent's tokens: `t + SelfAttn(LN1
/// t)`, `+ CrossAttn(LN2 t, C)`, `+ MLP(LN3 t)` (`ln1`, `attn`, `ln2`,
/// `cross.{q, kv, out}`, `ln3`, `mlp`): a [`Block`] whose MLP norm is `ln3`,
/// with a cross-attention to the conditions between.
#[derive(Debug, Clone)]
pub struct CrossBlock {
    block: Block,
    ln: Norm,
    q: Dense,
    kv: Dense,
    out: Dense,
}

impl CrossBlock {
    pub fn new(width: usize, cond_width: usize, heads: usize, vb: &Vars) -> Result<Self> {
        let block = Block::from_parts(Norm::load(width, &vb.pp("ln1"))?, &vb.pp("attn"), Norm::load(width, &vb.pp("ln3"))?,
                                      &vb.pp("mlp"), 4 * width, heads)?;
        let cross = vb.pp("cross");
        Ok(CrossBlock {
            block,
            ln: Norm::load(width, &vb.pp("ln2"))?,
            q: Dense::load(width, width, &cross.pp("q"))?,
            kv: Dense::load(cond_width, 2 * width, &cross.pp("kv"))?,
            out: Dense::load(width, width, &cross.pp("out"))?,
        })
    }

    /// `x`: n tokens (n, c), in place; `cond`: (n_c, cond_width).
    fn forward_tokens(&self, x: &mut [f32], n: usize, cond: &[f32], n_c: usize, s: &mut Scratch) -> Result<()> {
        let w = self.block.width();
        if x.len() != n * w || cond.len() != n_c * self.kv.d_in() || n_c == 0 {
            candle_core::bail!("{} token values for {n} x {w}, or {} condition values for {n_c} x {}", x.len(), cond.len(),
                               self.kv.d_in());
        }
        let (h, d) = (self.block.heads, w / self.block.heads);
        self.block.self_attention(x, n, false, s, None);
        self.ln.forward(x, &mut s.h);
        s.qkv.resize(n * w, 0.0);
        self.q.forward(&s.h, n, &mut s.qkv, false);
        s.kv.resize(n_c * 2 * w, 0.0);
        self.kv.forward(cond, n_c, &mut s.kv, false);
        s.y.clear();
        s.y.resize(n * w, 0.0);
        let (q, k, v) = (Rows { data: &s.qkv, ld: w, off: 0 }, Rows { data: &s.kv, ld: 2 * w, off: 0 },
                         Rows { data: &s.kv, ld: 2 * w, off: w });
        attend(q, k, v, n, n_c, h, d, false, &mut s.att, &mut s.keys, &mut s.values, &mut s.y);
        self.out.forward(&s.y, n, x, true);
        self.block.feed_forward(x, n, s);
        Ok(())
    }

    /// # Shapes
    /// `x`: (b, c, h, w), `cond`: (b, n_c, cond_width) -> (b, c, h, w).
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let (b, c, hh, ww) = x.dims4()?;
        let (cb, n_c, cw) = cond.dims3()?;
        if cb != b || c != self.block.width() {
            candle_core::bail!("a transformer block of width {} given {:?} with conditions {:?}", self.block.width(), x.dims(),
                               cond.dims());
        }
        let n = hh * ww;
        let xv = f32s(x)?;
        let cv = f32s(cond)?;
        let mut out = vec![0f32; xv.len()];
        let mut s = Scratch::default();
        let mut t = vec![0f32; n * c];
        for i in 0..b {
            let img = &xv[i * c * n..][..c * n];
            for ch in 0..c {
                for p in 0..n {
                    t[p * c + ch] = img[ch * n + p];
                }
            }
            self.forward_tokens(&mut t, n, &cv[i * n_c * cw..][..n_c * cw], n_c, &mut s)?;
            let o = &mut out[i * c * n..][..c * n];
            for ch in 0..c {
                for p in 0..n {
                    o[ch * n + p] = t[p * c + ch];
                }
            }
        }
        Tensor::from_vec(out, (b, c, hh, ww), x.device())
    }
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

/// SiLU on a convolution's input, fused into its packing.
pub const SILU: Fuse<'static> = Fuse { silu: true, extra_bias: None, residual: None };

/// A 3x3 convolution with padding 1 (`weight` (cout, cin, 3, 3), `bias`),
/// stride 1 or 2, the UNet's and the VAE's: [`conv3`], computed directly
/// from a padded copy of the input, with the SiLU before it, a 2x nearest
/// upsampling, an extra bias and a residual fused where asked.
#[derive(Debug, Clone)]
pub struct Conv3 {
    w: Arc<ConvWeights>,
    stride: usize,
}

impl Conv3 {
    pub fn new(cin: usize, cout: usize, stride: usize, vb: &Vars) -> Result<Self> {
        if stride != 1 && stride != 2 {
            candle_core::bail!("a 3x3 convolution of stride {stride}; strides 1 and 2 are supported");
        }
        let weight = f32s(&vb.get((cout, cin, 3, 3), "weight")?)?;
        let bias = f32s(&vb.get(cout, "bias")?)?;
        Ok(Conv3 { w: Arc::new(ConvWeights::new(&weight, &bias, cin, 9)), stride })
    }

    /// (n, cin, h, w) -> (n, cout, h', w') (half the size for stride 2).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_fused(x, false, Fuse::default())
    }

    /// The packed weights, for a kernel that runs this convolution inside a fused pass.
    pub(crate) fn weights(&self) -> &ConvWeights {
        &self.w
    }

    /// `conv(up?(silu?(x))) + extra_bias + residual` in one pass over the
    /// image (see [`Fuse`]); `upsample` (a nearest 2x first, stride 1 only)
    /// doubles the size.
    pub fn forward_fused(&self, x: &Tensor, upsample: bool, f: Fuse) -> Result<Tensor> {
        let (n, cin, h, wd) = x.dims4()?;
        let sample = match (upsample, self.stride) {
            (false, 1) => Sample::Same,
            (true, 1) => Sample::Up,
            (false, _) => Sample::Down,
            (true, _) => candle_core::bail!("a stride-2 convolution cannot upsample its input"),
        };
        if cin != self.w.cin() || h == 0 || wd == 0 {
            candle_core::bail!("a convolution of {} input channels given {:?}", self.w.cin(), x.dims());
        }
        let (oh, ow) = sample.out_size(h, wd);
        let cout = self.w.cout();
        if f.extra_bias.is_some_and(|e| e.dims() != [n, cout]) {
            candle_core::bail!("an extra bias of {:?} for {n} images of {cout} channels", f.extra_bias.map(|e| e.dims()));
        }
        let extra = f.extra_bias.map(f32s).transpose()?;
        let mut out = match f.residual {
            Some(r) if r.dims() == [n, cout, oh, ow] => f32s(r)?,
            Some(r) => candle_core::bail!("a residual of {:?} for an output of {:?}", r.dims(), [n, cout, oh, ow]),
            None => vec![0f32; n * cout * oh * ow],
        };
        with_f32s(x, |xv| {
            for (i, (img, o)) in xv.chunks_exact(cin * h * wd).zip(out.chunks_exact_mut(cout * oh * ow)).enumerate() {
                let c = Conv3In {
                    x: img,
                    cin,
                    h,
                    w: wd,
                    sample,
                    silu: f.silu,
                    extra_bias: extra.as_ref().map(|e| &e[i * cout..][..cout]),
                    add: f.residual.is_some(),
                };
                conv3(c, &self.w, o);
            }
        })?;
        Tensor::from_vec(out, (n, cout, oh, ow), x.device())
    }
}

/// A 1x1 convolution (`weight` (cout, cin, 1, 1), `bias`; a residual
/// block's skip when the width changes) on the same tiles ([`conv1`]).
#[derive(Debug, Clone)]
pub struct Conv1 {
    w: ConvWeights,
}

impl Conv1 {
    pub fn new(cin: usize, cout: usize, vb: &Vars) -> Result<Self> {
        let (weight, bias) = (f32s(&vb.get((cout, cin, 1, 1), "weight")?)?, f32s(&vb.get(cout, "bias")?)?);
        Ok(Conv1 { w: ConvWeights::new(&weight, &bias, cin, 1) })
    }

    /// (b, cin, h, w) -> (b, cout, h, w).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, cin, h, w) = x.dims4()?;
        if cin != self.w.cin() {
            candle_core::bail!("a 1x1 convolution of {} input channels given {:?}", self.w.cin(), x.dims());
        }
        let cout = self.w.cout();
        let mut out = vec![0f32; b * cout * h * w];
        with_f32s(x, |xv| {
            for (xi, oi) in xv.chunks_exact(cin * h * w).zip(out.chunks_exact_mut(cout * h * w)) {
                conv1(xi, h * w, &self.w, oi, false);
            }
        })?;
        Tensor::from_vec(out, (b, cout, h, w), x.device())
    }
}

/// GroupNorm (`weight`, `bias`) and the SiLU after it, in one pass ([`group_norm`]).
#[derive(Debug, Clone)]
pub struct NormAct {
    groups: usize,
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl NormAct {
    pub fn new(groups: usize, c: usize, vb: &Vars) -> Result<Self> {
        if groups == 0 || c % groups != 0 {
            candle_core::bail!("GroupNorm of {c} channels in {groups} groups");
        }
        Ok(NormAct { groups, gamma: f32s(&vb.get(c, "weight")?)?, beta: f32s(&vb.get(c, "bias")?)? })
    }

    /// silu(GroupNorm(x)) on (b, c, h, w).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        if c != self.gamma.len() {
            candle_core::bail!("GroupNorm of {} channels given {:?}", self.gamma.len(), x.dims());
        }
        let xv = f32s(x)?;
        let mut out = vec![0f32; xv.len()];
        for (xi, oi) in xv.chunks_exact(c * h * w).zip(out.chunks_exact_mut(c * h * w)) {
            group_norm(xi, c, h * w, self.groups, &self.gamma, &self.beta, GN_EPS as f32, true, oi);
        }
        Tensor::from_vec(out, (b, c, h, w), x.device())
    }
}

/// L2-normalizes the last dimension.
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.clamp(1e-12, f64::MAX)?;
    x.broadcast_div(&n)
}

/// A [`Dense`] layer on tensors, (…, d_in) -> (…, d_out): the layers written
/// on candle's ops (the conditioner's projections, the action MLPs, Φ_V's
/// patch embedding, the timestep MLPs) run the blocks' packed product too,
/// not candle's matmul (which at these sizes spends more in dispatch and
/// packing than in arithmetic).
#[derive(Debug, Clone)]
pub struct Linear(Dense);

impl candle_core::Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let d = &self.0;
        let (dims, d_in) = (x.dims(), d.d_in());
        if dims.last() != Some(&d_in) {
            candle_core::bail!("a dense layer of {d_in} inputs given {dims:?}");
        }
        let m = x.elem_count() / d_in.max(1);
        let mut out = vec![0f32; m * d.d_out()];
        with_f32s(x, |xs| d.forward(xs, m, &mut out, false))?;
        let mut od = dims.to_vec();
        *od.last_mut().expect("dims has a last") = d.d_out();
        Tensor::from_vec(out, od, x.device())
    }
}

/// A linear layer (`weight`, `bias`) under `vb`.
pub fn linear(d_in: usize, d_out: usize, vb: &Vars) -> Result<Linear> {
    Dense::load(d_in, d_out, vb).map(Linear)
}

/// A linear layer without a bias (`weight`) under `vb`.
pub fn linear_no_bias(d_in: usize, d_out: usize, vb: &Vars) -> Result<Linear> {
    Dense::shared(&vb.get((d_out, d_in), "weight")?, None, vb.q8_blocks("weight")).map(Linear)
}

/// candle_nn's LayerNorm (`weight`, `bias`, eps [`LN_EPS`]) under `vb`.
pub fn layer_norm_module(width: usize, vb: &Vars) -> Result<candle_nn::LayerNorm> {
    candle_nn::layer_norm(width, LN_EPS, vb.vb())
}

/// candle_nn's embedding table (`weight`) under `vb`.
pub fn embedding(n: usize, width: usize, vb: &Vars) -> Result<candle_nn::Embedding> {
    candle_nn::embedding(n, width, vb.vb())
}
