//! The layers as plain compositions of candle's ops, built from the same
//! weights (a `VarBuilder` over the module's tensors): the reference every
//! layer's one forward over the kernels is compared with.

use candle_core::{Device, Module, Tensor, D};
use candle_nn::{Conv2dConfig, VarBuilder};

const EPS: f64 = 1e-5;

fn linear(vb: &VarBuilder, d_in: usize, d_out: usize, x: &Tensor) -> Tensor {
    candle_nn::linear(d_in, d_out, vb.clone()).unwrap().forward(x).unwrap()
}

fn layer_norm(vb: &VarBuilder, width: usize, x: &Tensor) -> Tensor {
    candle_nn::layer_norm(width, EPS, vb.clone()).unwrap().forward(x).unwrap()
}

/// (t, t) additive mask: 0 on and below the diagonal, -inf above.
fn causal_mask(t: usize) -> Tensor {
    let v: Vec<f32> = (0..t * t).map(|k| if k % t > k / t { f32::NEG_INFINITY } else { 0.0 }).collect();
    Tensor::from_vec(v, (t, t), &Device::Cpu).unwrap()
}

/// Softmax attention of q (b, h, n, d) over k, v (b, h, m, d), with an additive mask (n, m).
fn attend(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Tensor {
    let d = q.dim(3).unwrap();
    let mut att = (q.matmul(&k.t().unwrap().contiguous().unwrap()).unwrap() / (d as f64).sqrt()).unwrap();
    if let Some(m) = mask {
        att = att.broadcast_add(m).unwrap();
    }
    candle_nn::ops::softmax_last_dim(&att).unwrap().matmul(v).unwrap()
}

/// Multi-head self-attention (`qkv`, `out`) on (b, t, c).
pub fn attention(vb: &VarBuilder, heads: usize, x: &Tensor, causal: bool) -> Tensor {
    let (b, t, c) = x.dims3().unwrap();
    let (h, d) = (heads, c / heads);
    let qkv = linear(&vb.pp("qkv"), c, 3 * c, x).reshape((b, t, 3, h, d)).unwrap().permute((2, 0, 3, 1, 4)).unwrap();
    let [q, k, v] = [0, 1, 2].map(|i| qkv.get(i).unwrap().contiguous().unwrap());
    let y = attend(&q, &k, &v, causal.then(|| causal_mask(t)).as_ref());
    linear(&vb.pp("out"), c, c, &y.transpose(1, 2).unwrap().reshape((b, t, c)).unwrap())
}

fn mlp(vb: &VarBuilder, width: usize, hidden: usize, x: &Tensor) -> Tensor {
    linear(&vb.pp("fc2"), hidden, width, &linear(&vb.pp("fc1"), width, hidden, x).silu().unwrap())
}

/// The pre-LN block (`ln1`, `attn`, `ln2`, `mlp`) on (b, t, c).
pub fn block(vb: &VarBuilder, width: usize, heads: usize, ratio: usize, x: &Tensor, causal: bool) -> Tensor {
    let x = (x + attention(&vb.pp("attn"), heads, &layer_norm(&vb.pp("ln1"), width, x), causal)).unwrap();
    (&x + mlp(&vb.pp("mlp"), width, ratio * width, &layer_norm(&vb.pp("ln2"), width, &x))).unwrap()
}

/// `blocks.{i}` in order.
pub fn blocks(vb: &VarBuilder, n: usize, width: usize, heads: usize, ratio: usize, x: &Tensor, causal: bool) -> Tensor {
    (0..n).fold(x.clone(), |x, i| block(&vb.pp(format!("blocks.{i}")), width, heads, ratio, &x, causal))
}

/// The UNet's transformer block on (b, c, h, w) with conditions (b, n_c, cond_width).
pub fn cross_block(vb: &VarBuilder, c: usize, cond_width: usize, heads: usize, x: &Tensor, cond: &Tensor) -> Tensor {
    let (b, _, hh, ww) = x.dims4().unwrap();
    let nc = cond.dim(1).unwrap();
    let (h, d) = (heads, c / heads);
    let t = x.flatten_from(2).unwrap().transpose(1, 2).unwrap().contiguous().unwrap(); // (b, hw, c)
    let t = (&t + attention(&vb.pp("attn"), heads, &layer_norm(&vb.pp("ln1"), c, &t), false)).unwrap();
    let cv = vb.pp("cross");
    let n = t.dim(1).unwrap();
    let q = linear(&cv.pp("q"), c, c, &layer_norm(&vb.pp("ln2"), c, &t)).reshape((b, n, h, d)).unwrap();
    let q = q.transpose(1, 2).unwrap().contiguous().unwrap();
    let kv = linear(&cv.pp("kv"), cond_width, 2 * c, cond).reshape((b, nc, 2, h, d)).unwrap().permute((2, 0, 3, 1, 4)).unwrap();
    let (k, v) = (kv.get(0).unwrap().contiguous().unwrap(), kv.get(1).unwrap().contiguous().unwrap());
    let y = attend(&q, &k, &v, None).transpose(1, 2).unwrap().reshape((b, n, c)).unwrap();
    let t = (&t + linear(&cv.pp("out"), c, c, &y)).unwrap();
    let t = (&t + mlp(&vb.pp("mlp"), c, 4 * c, &layer_norm(&vb.pp("ln3"), c, &t))).unwrap();
    t.transpose(1, 2).unwrap().reshape((b, c, hh, ww)).unwrap()
}

/// candle's 3x3 convolution, padding 1.
pub fn conv3(vb: &VarBuilder, cin: usize, cout: usize, stride: usize, x: &Tensor) -> Tensor {
    let cfg = Conv2dConfig { padding: 1, stride, ..Default::default() };
    candle_nn::conv2d(cin, cout, 3, cfg, vb.clone()).unwrap().forward(x).unwrap()
}

/// candle's 1x1 convolution.
pub fn conv1(vb: &VarBuilder, cin: usize, cout: usize, x: &Tensor) -> Tensor {
    candle_nn::conv2d(cin, cout, 1, Default::default(), vb.clone()).unwrap().forward(x).unwrap()
}

/// silu(GroupNorm(x)).
pub fn group_norm_silu(vb: &VarBuilder, groups: usize, c: usize, x: &Tensor) -> Tensor {
    candle_nn::group_norm(groups, c, EPS, vb.clone()).unwrap().forward(x).unwrap().silu().unwrap()
}

/// The UNet's residual block: skip(x) + conv2(silu(norm2(conv1(silu(norm1 x)) + time(temb)))).
pub fn unet_res_block(vb: &VarBuilder, cin: usize, cout: usize, td: usize, groups: usize, x: &Tensor, temb: &Tensor) -> Tensor {
    let t = linear(&vb.pp("time"), td, cout, temb).unsqueeze(2).unwrap().unsqueeze(3).unwrap();
    let h = conv3(&vb.pp("conv1"), cin, cout, 1, &group_norm_silu(&vb.pp("norm1"), groups, cin, x)).broadcast_add(&t).unwrap();
    let h = conv3(&vb.pp("conv2"), cout, cout, 1, &group_norm_silu(&vb.pp("norm2"), groups, cout, &h));
    let skip = if cin != cout { conv1(&vb.pp("skip"), cin, cout, x) } else { x.clone() };
    (skip + h).unwrap()
}

/// The block-wise causal cross-attention: query i sees the tokens of time
/// steps >= its own; a query that sees none gets zero before `out`.
pub fn cca(vb: &VarBuilder, width: usize, kv_width: usize, heads: usize, queries: &Tensor, tokens: &Tensor,
           q_time: &[usize], kv_time: &[usize]) -> Tensor {
    let (b, nq, c) = queries.dims3().unwrap();
    let nkv = tokens.dim(1).unwrap();
    let (h, d) = (heads, c / heads);
    let q = linear(&vb.pp("q"), width, width, queries).reshape((b, nq, h, d)).unwrap().transpose(1, 2).unwrap().contiguous().unwrap();
    let kv = linear(&vb.pp("kv"), kv_width, 2 * width, tokens).reshape((b, nkv, 2, h, d)).unwrap().permute((2, 0, 3, 1, 4)).unwrap();
    let (k, v) = (kv.get(0).unwrap().contiguous().unwrap(), kv.get(1).unwrap().contiguous().unwrap());
    let att = (q.matmul(&k.t().unwrap().contiguous().unwrap()).unwrap() / (d as f64).sqrt()).unwrap();
    let allowed: Vec<bool> = q_time.iter().flat_map(|&i| kv_time.iter().map(move |&j| j >= i)).collect();
    let add: Vec<f32> = allowed.iter().map(|&ok| if ok { 0.0 } else { f32::NEG_INFINITY }).collect();
    let keep: Vec<f32> = allowed.chunks(nkv).map(|r| if r.iter().any(|&x| x) { 1.0 } else { 0.0 }).collect();
    let att = att.broadcast_add(&Tensor::from_vec(add, (nq, nkv), &Device::Cpu).unwrap()).unwrap();
    let max = att.max_keepdim(D::Minus1).unwrap().broadcast_maximum(&Tensor::new(-1e30f32, &Device::Cpu).unwrap()).unwrap();
    let e = att.broadcast_sub(&max).unwrap().exp().unwrap();
    let w = e.broadcast_div(&e.sum_keepdim(D::Minus1).unwrap().clamp(1e-30, f64::MAX).unwrap()).unwrap();
    let w = w.broadcast_mul(&Tensor::from_vec(keep, (nq, 1), &Device::Cpu).unwrap()).unwrap();
    let y = w.matmul(&v).unwrap().transpose(1, 2).unwrap().reshape((b, nq, c)).unwrap();
    linear(&vb.pp("out"), width, width, &y)
}
